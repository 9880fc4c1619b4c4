"""OpenSim .mot/.sto: the real Gait2392 IK result, exact headers, round trips and bad files."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_NAMES, TRANSLATION_INDICES
from gaitsam.io.opensim import MotFileError, read_coordinates, read_mot, write_coordinates, write_mot

MOT = "motion/opensim_gait2392_subject01_walk1_ik.mot"


def test_reads_the_real_gait2392_ik_file(shared_data: Path) -> None:
    table = read_mot(shared_data / MOT)
    assert table.time.size == 211
    assert table.header["name"] == "Coordinates"
    assert table.header["version"] == "1"
    assert table.header["nColumns"] == "24"
    assert table.in_degrees
    assert table.time[0] == 0.5 and table.time[-1] == 4.0
    assert np.diff(table.time) == pytest.approx(1 / 60, abs=1e-7)
    assert set(COORDINATE_NAMES) <= set(table.columns)
    # First row as printed in the file.
    assert table.column("pelvis_tilt")[0] == 4.76281529
    assert table.column("knee_angle_r")[0] == -19.85408256


def test_read_coordinates_converts_angles_only(shared_data: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="gaitsam.io.opensim"):
        t, q, missing = read_coordinates(shared_data / MOT)
    assert missing == []
    assert q.shape == (211, 18) and np.isfinite(q).all()
    assert t[0] == 0.5
    # pelvis_tilt 4.76281529 deg -> rad; pelvis_tx stays metres.
    assert q[0, 0] == pytest.approx(np.deg2rad(4.76281529), rel=1e-15)
    assert q[0, COORDINATE_NAMES.index("pelvis_ty")] == 1.03324624
    assert q[0, COORDINATE_NAMES.index("knee_angle_r")] == pytest.approx(np.deg2rad(-19.85408256))
    # The left leg is found by name, not by position (mtp_angle_r sits between the legs in the file).
    assert q[0, COORDINATE_NAMES.index("hip_flexion_l")] == pytest.approx(np.deg2rad(-14.47826053))
    assert "mtp_angle_r" in caplog.text and "lumbar_extension" in caplog.text
    # Walking knee flexion stays within a plausible range (negative = flexion in OpenSim).
    knee = np.rad2deg(q[:, COORDINATE_NAMES.index("knee_angle_r")])
    assert -75 < knee.min() < -50 and knee.max() < 5


def test_write_mot_has_the_exact_opensim_header(tmp_path: Path) -> None:
    path = write_mot(tmp_path / "a.mot", [0.0, 0.01], ["a", "b"], [[1.0, 2.0], [3.0, 4.5]], name="Trial")
    lines = path.read_text().splitlines()
    assert lines[:7] == ["Trial", "version=1", "nRows=2", "nColumns=3", "inDegrees=yes", "endheader", "time\ta\tb"]
    assert lines[7] == "0\t1\t2"
    assert lines[8] == "0.01\t3\t4.5"


def test_mot_round_trip_is_identical_to_printed_precision(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    time = np.cumsum(rng.uniform(0.005, 0.02, 50))
    data = rng.normal(0, 30, (50, 4))
    write_mot(tmp_path / "r.sto", time, ["w", "x", "y", "z"], data, in_degrees=False, digits=17)
    back = read_mot(tmp_path / "r.sto")
    np.testing.assert_array_equal(back.time, time)
    np.testing.assert_array_equal(back.data, data)
    assert back.columns == ["w", "x", "y", "z"] and not back.in_degrees
    # At the default 12 digits the values agree to 12 significant digits.
    write_mot(tmp_path / "r12.mot", time, ["w", "x", "y", "z"], data)
    np.testing.assert_allclose(read_mot(tmp_path / "r12.mot").data, data, rtol=1e-11)


def test_coordinates_round_trip(tmp_path: Path, shared_data: Path) -> None:
    t, q, _ = read_coordinates(shared_data / MOT)
    write_coordinates(tmp_path / "q.mot", t, q)
    table = read_mot(tmp_path / "q.mot")
    assert table.columns == list(COORDINATE_NAMES) and table.in_degrees
    # Translations are written in metres even with inDegrees=yes.
    np.testing.assert_allclose(table.data[:, TRANSLATION_INDICES], q[:, TRANSLATION_INDICES], rtol=1e-12)
    t2, q2, missing = read_coordinates(tmp_path / "q.mot")
    assert missing == []
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_allclose(q2, q, rtol=1e-11, atol=1e-15)


def test_missing_coordinates_are_nan_and_listed(tmp_path: Path) -> None:
    write_mot(tmp_path / "p.mot", [0.0, 1.0], ["knee_angle_r", "pelvis_ty"], [[-10.0, 0.9], [-20.0, 0.95]])
    _, q, missing = read_coordinates(tmp_path / "p.mot")
    assert len(missing) == 16 and "knee_angle_r" not in missing
    assert np.isnan(q[:, 0]).all()
    np.testing.assert_allclose(q[:, COORDINATE_NAMES.index("knee_angle_r")], np.deg2rad([-10.0, -20.0]))
    np.testing.assert_array_equal(q[:, COORDINATE_NAMES.index("pelvis_ty")], [0.9, 0.95])


def write_text(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.mot"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("x\nversion=1\ntime\ta\n0\t1\n", "no 'endheader'"),
        ("x\nnRows=3\nendheader\ntime\ta\n0\t1\n1\t2\n", "line 2: nRows=3 but the table has 2"),
        ("x\nnColumns=3\nendheader\ntime\ta\n0\t1\n", "line 2: nColumns=3 but the table has 2"),
        ("x\nendheader\ntime\ta\n0\t1\n1\t2\t3\n", "line 5: 3 values for 2 columns"),
        ("x\nendheader\ntime\ta\n0\t1\n1\tabc\n", "line 5: not a number"),
        ("x\nendheader\ntime\ta\n0\t1\n0\t2\n", "line 5: time 0.0 does not increase"),
        ("x\nendheader\nframe\ta\n0\t1\n", "line 3: the first column must be 'time'"),
    ],
)
def test_bad_files_name_the_file_and_line(tmp_path: Path, text: str, expected: str) -> None:
    path = write_text(tmp_path, text)
    with pytest.raises(MotFileError) as info:
        read_mot(path)
    assert str(path) in str(info.value)
    assert expected in str(info.value)


def test_space_separated_files_are_read(tmp_path: Path) -> None:
    path = write_text(tmp_path, "x\ninDegrees=no\nendheader\ntime  a  b\n0  1  2\n0.5  3  4\n")
    table = read_mot(path)
    assert table.columns == ["a", "b"] and not table.in_degrees
    np.testing.assert_array_equal(table.data, [[1, 2], [3, 4]])


def test_opensim4_state_columns_are_matched(tmp_path: Path) -> None:
    columns = [
        "/jointset/knee_r/knee_angle_r/value",
        "/jointset/knee_r/knee_angle_r/speed",
        "/jointset/ground_pelvis/pelvis_ty/value",
    ]
    write_mot(tmp_path / "states.sto", [0.0, 0.1], columns, [[-0.5, 1.0, 0.9], [-0.6, 1.2, 0.95]], in_degrees=False)
    _, q, missing = read_coordinates(tmp_path / "states.sto")
    assert len(missing) == 16
    np.testing.assert_array_equal(q[:, COORDINATE_NAMES.index("knee_angle_r")], [-0.5, -0.6])
    np.testing.assert_array_equal(q[:, COORDINATE_NAMES.index("pelvis_ty")], [0.9, 0.95])
