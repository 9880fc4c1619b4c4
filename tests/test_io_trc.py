"""TRC: the standard header layout and round trips in mm and m, with missing samples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gaitsam.io.c3d import read_c3d
from gaitsam.io.trc import TrcFileError, read_trc, write_trc


def sample_markers(n: int = 30) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    t = 0.5 + np.arange(n) / 60.0
    rng = np.random.default_rng(1)
    heel_r = np.column_stack([1.1 * t, 0.05 + 0.02 * np.sin(7 * t), np.full(n, 0.09)])
    sacrum = rng.normal([0.5, 1.0, 0.0], 0.01, (n, 3))
    sacrum[4:7] = np.nan  # occluded
    return t, {"heel_r": heel_r, "sacrum": sacrum}


def test_header_layout(tmp_path: Path) -> None:
    t, markers = sample_markers()
    path = write_trc(tmp_path / "walk.trc", t, markers)
    lines = path.read_text().splitlines()
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\twalk.trc"
    assert lines[1].split("\t") == [
        "DataRate",
        "CameraRate",
        "NumFrames",
        "NumMarkers",
        "Units",
        "OrigDataRate",
        "OrigDataStartFrame",
        "OrigNumFrames",
    ]
    assert lines[2].split("\t") == ["60", "60", "30", "2", "mm", "60", "1", "30"]
    assert lines[3] == "Frame#\tTime\theel_r\t\t\tsacrum"
    assert lines[4] == "\t\tX1\tY1\tZ1\tX2\tY2\tZ2"
    assert lines[5] == ""
    first = lines[6].split("\t")
    assert first[:2] == ["1", "0.5"]
    assert float(first[2]) == pytest.approx(1.1 * 0.5 * 1000)  # mm
    assert lines[6 + 4].split("\t")[5:8] == ["", "", ""]  # occluded sacrum


@pytest.mark.parametrize("units", ["mm", "m"])
def test_round_trip(tmp_path: Path, units: str) -> None:
    t, markers = sample_markers()
    write_trc(tmp_path / "r.trc", t, markers, units=units, digits=17)
    back = read_trc(tmp_path / "r.trc")
    assert back.units == units
    assert back.data_rate == pytest.approx(60.0)
    np.testing.assert_array_equal(back.time, t)
    np.testing.assert_array_equal(back.frame, np.arange(1, 31))
    assert list(back.markers) == ["heel_r", "sacrum"]
    for name, p in markers.items():
        np.testing.assert_allclose(back.markers[name], p, rtol=1e-15, atol=0)  # NaN where NaN


def test_real_c3d_markers_to_trc(tmp_path: Path, shared_data: Path) -> None:
    data = read_c3d(shared_data / "c3d" / "c3dorg_gait_pig.c3d")
    markers = {name: data.point(name) for name in ("A22:SACR", "A22:LANK", "A22:RANK")}
    write_trc(tmp_path / "pig.trc", data.point_time, markers)
    back = read_trc(tmp_path / "pig.trc")
    assert back.time.size == 142 and back.data_rate == pytest.approx(50.0)
    for name, p in markers.items():
        np.testing.assert_allclose(back.markers[name], p, rtol=1e-9, atol=1e-12)


def test_bad_trc_names_file_and_line(tmp_path: Path) -> None:
    t, markers = sample_markers()
    path = write_trc(tmp_path / "b.trc", t, markers)
    good = path.read_text().splitlines()
    lines = list(good)
    lines[8] = lines[8].replace("\t", "\tx", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(TrcFileError, match=r"b\.trc: line 9: not a number"):
        read_trc(path)
    path.write_text("\n".join(good[:-2]) + "\n")
    with pytest.raises(TrcFileError, match="NumFrames = 30 but the file has 28 rows"):
        read_trc(path)
