"""Subject files: round trip and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import tomli_w

from gaitsam.subject import Subject, SubjectError


def test_round_trip(tmp_path):
    s = Subject(name="S07", femur_length_r=0.43, tibia_length_l=0.39)
    path = s.save(tmp_path / "subject.toml")
    back = Subject.load(path)
    assert back.name == "S07"
    assert back.femur_length_r == pytest.approx(0.43)
    assert back.tibia_length_l == pytest.approx(0.39)
    for unit in s.units:
        for attr in ("segment_T_unit", "unit_T_imu", "unit_T_left", "unit_T_right"):
            np.testing.assert_allclose(getattr(back.units[unit], attr), getattr(s.units[unit], attr), atol=1e-12)
        assert back.units[unit].marker_ids == s.units[unit].marker_ids
    assert len(back.marker_id_map()) == 9


def test_missing_field_is_named(tmp_path):
    d = Subject().to_dict()
    del d["skeleton"]["femur_length_l"]
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(d))
    with pytest.raises(SubjectError, match=r"bad.toml.*skeleton\.femur_length_l"):
        Subject.load(path)


def test_lengths_in_millimetres_are_refused(tmp_path):
    d = Subject().to_dict()
    d["skeleton"]["tibia_length_r"] = 415.0
    path = tmp_path / "mm.toml"
    path.write_text(tomli_w.dumps(d))
    with pytest.raises(SubjectError, match=r"tibia_length_r.*metres"):
        Subject.load(path)


def test_swapped_hips_are_detected():
    with pytest.raises(SubjectError, match="swapped"):
        Subject(hip_centre_r=np.array([-0.07, -0.066, -0.08]), hip_centre_l=np.array([-0.07, -0.066, 0.08]))


def test_missing_unit_and_bad_quaternion(tmp_path):
    d = Subject().to_dict()
    del d["units"]["heel_l"]
    path = tmp_path / "nounit.toml"
    path.write_text(tomli_w.dumps(d))
    with pytest.raises(SubjectError, match="heel_l"):
        Subject.load(path)
    d = Subject().to_dict()
    d["units"]["sacrum"]["unit_T_imu"]["quaternion"] = [2.0, 0.0, 0.0, 0.0]
    path.write_text(tomli_w.dumps(d))
    with pytest.raises(SubjectError, match=r"units\.sacrum\.unit_T_imu\.quaternion"):
        Subject.load(path)


def test_a_number_too_large_for_a_float_is_a_clear_error(tmp_path):
    """The fuzz suite found an OverflowError traceback for a 400-digit integer in subject.toml."""
    import re
    from pathlib import Path

    from gaitsam.subject import Subject, SubjectError

    text = (Path(__file__).resolve().parents[1] / "data" / "sample" / "walk" / "subject.toml").read_text()
    field = re.search(r"^(\w+)\s*=\s*[-0-9.eE]+\s*$", text, re.M)
    path = tmp_path / "subject.toml"
    path.write_text(text.replace(field.group(0), f"{field.group(1)} = {'1' * 400}", 1))
    with pytest.raises(SubjectError, match="OverflowError"):
        Subject.load(path)
