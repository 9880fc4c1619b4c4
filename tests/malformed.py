"""The malformed sessions of issue 19, made from a valid session folder by editing its files.

Each function takes a session folder (a copy: it is edited in place) and turns it
into one of the inputs the bad-input audit found accepted or crashing.  They are
used by ``test_checks.py`` and by the fuzz corpus (``test_fuzz.py``,
``scripts/fuzz_readers.py``).  ``CASES`` maps a case name to its function and to
what gaitsam must do with it: ``"load"`` (refused by ``Session.load``), ``"inputs"``
(refused by the checks before estimation) or ``"warn"`` (estimated, with a warning).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np


def copy_session(source: Path, folder: Path) -> Path:
    shutil.copytree(source, folder)
    return folder


def edit_csv(path: Path, edit: Callable[[dict[str, list[str]]], dict[str, list[str]] | None]) -> None:
    """Rewrite a gaitsam CSV after ``edit`` changed its columns (name → list of field texts)."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:] if line]
    columns = {name: [row[i] for row in rows] for i, name in enumerate(header)}
    columns = edit(columns) or columns
    n = len(next(iter(columns.values())))
    out = [",".join(columns)] + [",".join(columns[c][k] for c in columns) for k in range(n)]
    path.write_text("\n".join(out) + "\n")


def _scale(columns: dict[str, list[str]], names: tuple[str, ...], factor: float, offset: float = 0.0) -> None:
    for name in names:
        columns[name] = [repr(float(v) * factor + offset) if v else v for v in columns[name]]


def _imu_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("imu_*.csv"))


def markers_in_millimetres(folder: Path) -> None:
    edit_csv(folder / "markers.csv", lambda c: _scale(c, ("px", "py", "pz", "alt_px", "alt_py", "alt_pz"), 1000.0))


def acc_in_milli_g(folder: Path) -> None:
    for path in _imu_files(folder):
        edit_csv(path, lambda c: _scale(c, ("acc_x", "acc_y", "acc_z"), 1000.0 / 9.81))


def gyro_in_deg_s(folder: Path) -> None:
    for path in _imu_files(folder):
        edit_csv(path, lambda c: _scale(c, ("gyro_x", "gyro_y", "gyro_z"), 180.0 / np.pi))


def quaternions_scalar_last(folder: Path) -> None:
    def swap(c: dict[str, list[str]]) -> None:
        for prefix in ("", "alt_"):
            w, x, y, z = (c[f"{prefix}q{k}"] for k in "wxyz")
            c[f"{prefix}qw"], c[f"{prefix}qx"], c[f"{prefix}qy"], c[f"{prefix}qz"] = x, y, z, w

    edit_csv(folder / "markers.csv", swap)


def imu_clock_in_milliseconds(folder: Path) -> None:
    for path in _imu_files(folder):
        edit_csv(path, lambda c: _scale(c, ("t",), 1000.0))


def imu_clock_not_overlapping(folder: Path) -> None:
    """IMU times on another clock (Unix time), cameras from 0."""
    for path in _imu_files(folder):
        edit_csv(path, lambda c: _scale(c, ("t",), 1.0, 1.7e9))


def unit_never_seen(folder: Path) -> None:
    def drop(c: dict[str, list[str]]) -> dict[str, list[str]]:
        keep = [k for k, u in enumerate(c["unit"]) if u != "heel_l"]
        return {name: [values[k] for k in keep] for name, values in c.items()}

    edit_csv(folder / "markers.csv", drop)


def stuck_imu(folder: Path) -> None:
    def freeze(c: dict[str, list[str]]) -> None:
        for name in ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z"):
            c[name] = [c[name][0]] * len(c[name])

    edit_csv(folder / "imu_heel_r.csv", freeze)


def imu_covering_two_seconds(folder: Path) -> None:
    def cut(c: dict[str, list[str]]) -> dict[str, list[str]]:
        keep = [k for k, t in enumerate(c["t"]) if float(t) < 2.0]
        return {name: [values[k] for k in keep] for name, values in c.items()}

    for path in _imu_files(folder):
        edit_csv(path, cut)


def one_sample(folder: Path) -> None:
    """One IMU sample per unit and one camera frame."""

    def first(c: dict[str, list[str]]) -> dict[str, list[str]]:
        return {name: values[:1] for name, values in c.items()}

    for path in _imu_files(folder):
        edit_csv(path, first)
    one_camera_frame(folder)


def one_camera_frame(folder: Path) -> None:
    """Whole IMU streams but a single camera frame."""

    def first_frame(c: dict[str, list[str]]) -> dict[str, list[str]]:
        keep = [k for k, f in enumerate(c["frame"]) if f == c["frame"][0]]
        return {name: [values[k] for k in keep] for name, values in c.items()}

    edit_csv(folder / "markers.csv", first_frame)


def _toml_append(folder: Path, text: str) -> None:
    path = folder / "session.toml"
    path.write_text(path.read_text() + "\n" + text + "\n")


def _toml_replace(folder: Path, old: str, new: str) -> None:
    path = folder / "session.toml"
    text = path.read_text()
    assert old in text, (old, text)
    path.write_text(text.replace(old, new, 1))


def belt_speed_true(folder: Path) -> None:
    text = (folder / "session.toml").read_text()
    start = text.index("belt_speed = ")
    end = text.index("\n", start)
    (folder / "session.toml").write_text(text[:start] + "belt_speed = true" + text[end:])


def section_not_a_table(key: str, value: str) -> Callable[[Path], None]:
    """``cameras = 5`` and the like: a top-level key where session.toml has a table."""

    def make(folder: Path) -> None:
        path = folder / "session.toml"
        lines = path.read_text().splitlines()
        out, skip = [], False
        for line in lines:
            if line.strip().startswith("["):
                name = line.strip().strip("[]").split(".")[0]
                skip = name == key
            if not skip:
                out.append(line)
        path.write_text(f"{key} = {value}\n" + "\n".join(out) + "\n")

    return make


def imu_path_outside(folder: Path) -> None:
    _toml_replace(folder, 'heel_r = "imu_heel_r.csv"', 'heel_r = "/etc/passwd"')


def markers_fifo(folder: Path) -> None:
    import os

    path = folder / "markers.csv"
    path.unlink()
    os.mkfifo(path)


CASES: dict[str, tuple[Callable[[Path], None], str, str]] = {
    # name: (make, where it is stopped, a phrase of the message)
    "markers_in_millimetres": (markers_in_millimetres, "load", "millimetres"),
    "acc_in_milli_g": (acc_in_milli_g, "load", "milli-g"),
    "gyro_in_deg_s": (gyro_in_deg_s, "load", "deg/s"),
    "quaternions_scalar_last": (quaternions_scalar_last, "inputs", "scalar-last"),
    "imu_clock_in_milliseconds": (imu_clock_in_milliseconds, "load", "milliseconds"),
    "imu_clock_not_overlapping": (imu_clock_not_overlapping, "inputs", "never overlap"),
    "unit_never_seen": (unit_never_seen, "inputs", "never seen"),
    "stuck_imu": (stuck_imu, "inputs", "stuck"),
    "imu_covering_two_seconds": (imu_covering_two_seconds, "warn", "covers 2.0 s"),
    "one_sample": (one_sample, "load", "at least two samples"),
    "one_camera_frame": (one_camera_frame, "inputs", "1 camera frame"),
    "belt_speed_true": (belt_speed_true, "load", "belt_speed = True"),
    "cameras_5": (section_not_a_table("cameras", "5"), "load", "[cameras] must be a table"),
    "treadmill_5": (section_not_a_table("treadmill", "5"), "load", "[treadmill] must be a table"),
    "clock_x": (section_not_a_table("clock", '"x"'), "load", "[clock] must be a table"),
    "truth_yes": (section_not_a_table("truth", '"yes"'), "load", "[truth] must be a table"),
    "imu_path_outside": (imu_path_outside, "load", "points outside the session folder"),
    "markers_fifo": (markers_fifo, "load", "FIFO"),
}
