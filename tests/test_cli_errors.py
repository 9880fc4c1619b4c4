"""One error boundary (issue 19, deliverable 4): every failure is one line per problem, exit status 2.

Each line names the file (and row or field) and the fix; an unexpected exception names
its type and the command's inputs, and ``--debug`` (anywhere on the line) shows the
traceback.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from gaitsam.cli import main
from malformed import CASES, copy_session
from test_results import make_session, offset_method  # noqa: F401  (fixture)

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"
CONTROLS = Path(__file__).resolve().parents[1] / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv"
OFFSET = "truth-offset"


def failing(argv: list[str], capsys) -> list[str]:
    """Run, expect exit 2 with no traceback; return the error lines."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert lines and all(line.startswith(f"gaitsam {argv[0]}: error: ") for line in lines), err
    return lines


def test_an_unexpected_error_names_its_type_and_the_inputs_and_debug_shows_the_traceback(tmp_path, capsys, monkeypatch):
    from gaitsam.cli import info

    def broken(args):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(info, "run", broken)
    parser_func = info.register

    def register(subparsers):
        parser_func(subparsers)
        subparsers.choices["info"].set_defaults(func=broken)

    monkeypatch.setattr(info, "register", register)
    lines = failing(["info", str(SAMPLE)], capsys)
    assert len(lines) == 1
    assert "ZeroDivisionError" in lines[0] and str(SAMPLE) in lines[0] and "--debug" in lines[0]
    assert main(["info", str(SAMPLE), "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "ZeroDivisionError" in err


@pytest.mark.usefixtures("offset_method")
def test_an_estimator_failure_names_the_session_and_the_method(tmp_path, capsys):
    """GTSAM raises RuntimeError from a failed solve: the message says which session and method."""
    folder = tmp_path / "walk"
    make_session("walk", duration=2.0).save(folder)
    lines = failing(
        ["run", str(folder), "--method", OFFSET, "--set", "fail_on=walk", "--out", str(tmp_path / "r")], capsys
    )
    assert len(lines) == 1
    assert f"{folder}: {OFFSET} could not estimate this session (RuntimeError: deliberate failure" in lines[0]
    assert "gaitsam info" in lines[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("case", ["cameras_5", "treadmill_5", "clock_x", "truth_yes", "belt_speed_true"])
def test_session_toml_sections_of_the_wrong_kind_are_one_line_naming_the_file(case, tmp_path, capsys):
    folder = copy_session(SAMPLE, tmp_path / case)
    CASES[case][0](folder)
    for command in (["info", str(folder)], ["run", str(folder), "--method", "ekf-fs", "--out", str(tmp_path / "o")]):
        code = main(command)
        err = capsys.readouterr().err
        assert code == 2 and "Traceback" not in err and "session.toml" in err and CASES[case][2] in err, err


def test_a_short_row_of_a_gdi_table_names_the_row(tmp_path, capsys):
    table = tmp_path / "strides.csv"
    lines = CONTROLS.read_text().splitlines()
    table.write_text("\n".join([lines[0], lines[1], ",".join(lines[2].split(",")[:7])]) + "\n")
    (line,) = failing(["gdi", str(table), "--out", str(tmp_path / "g.csv")], capsys)
    assert f"{table}, row 3: 7 fields but the header has" in line


def test_a_nan_in_a_gdi_table_names_the_row_and_point(tmp_path, capsys):
    table = tmp_path / "strides.csv"
    lines = CONTROLS.read_text().splitlines()
    fields = lines[1].split(",")
    fields[-1] = "nan"
    table.write_text("\n".join([lines[0], ",".join(fields), *lines[2:40]]) + "\n")
    (line,) = failing(["gdi-basis", str(table), "--out", str(tmp_path / "b.json")], capsys)
    assert "row 2: GCpc_100 is nan" in line


def test_a_device_or_a_folder_as_an_input_file_is_refused_at_once(tmp_path, capsys):
    folder = copy_session(SAMPLE, tmp_path / "walk")
    (folder / "markers.csv").unlink()
    os.symlink("/dev/zero", folder / "markers.csv")
    argv = ["run", str(folder), "--method", "ekf-fs", "--out", str(tmp_path / "o")]
    (line,) = failing(argv, capsys)  # a symlink out of the folder: refused as such
    assert "points outside the session folder (/dev/zero)" in line
    toml = folder / "session.toml"
    toml.write_text(toml.read_text().replace("[session]\n", "[session]\nallow_external_files = true\n", 1))
    (line,) = failing(argv, capsys)  # allowed out: still not a file gaitsam reads (it would fill the memory)
    assert "markers.csv: a device, not a regular file" in line
    (line,) = failing(["gdi", str(tmp_path), "--out", str(tmp_path / "g.csv")], capsys)
    assert f"{tmp_path}: a folder, not a regular file" in line
    # A results folder given to `gait`: the trajectory inside it is named.
    (folder / "trajectory.npz").write_bytes(b"")
    (line,) = failing(["gait", str(folder), "--out", str(tmp_path / "g")], capsys)
    assert "is a folder, not a trajectory .npz" in line and f"gaitsam gait {folder / 'trajectory.npz'}" in line


def test_a_nan_in_a_motion_file_names_the_column_and_time(tmp_path, capsys):
    from gaitsam.io.opensim import write_coordinates
    from gaitsam.sim.simulate import simulate_session

    session = simulate_session("ideal", duration=3.0, seed=1)
    q = session.truth.q.copy()
    q[40, 9] = float("nan")
    mot = tmp_path / "walk.mot"
    write_coordinates(mot, session.truth.t, q)
    (line,) = failing(["gait", str(mot), "--out", str(tmp_path / "g")], capsys)
    assert f"{mot}: knee_angle_r is nan at time" in line and "fill the gap" in line


def test_ctrl_c_is_exit_130_without_a_traceback(capsys, monkeypatch):
    from gaitsam import session as session_module

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(session_module, "load_session", interrupted)
    assert main(["info", str(SAMPLE)]) == 130
    err = capsys.readouterr().err
    assert "stopped (Ctrl-C)" in err and "Traceback" not in err


def test_a_multi_problem_session_is_one_line_per_problem(tmp_path, capsys):
    folder = copy_session(SAMPLE, tmp_path / "walk")
    CASES["acc_in_milli_g"][0](folder)
    lines = failing(["run", str(folder), "--method", "ekf-fs", "--out", str(tmp_path / "o")], capsys)
    assert len(lines) == 3  # one per IMU file
    assert all("milli-g" in line and "imu_" in line for line in lines)
    shutil.rmtree(folder)


def test_gaitsams_own_warnings_are_one_line_naming_the_command(capsys):
    import warnings
    from pathlib import Path

    import gaitsam
    from gaitsam.cli import _one_line_warnings

    calls = []
    show = _one_line_warnings("run", lambda *a: calls.append(a))
    ours = str(Path(gaitsam.__file__).parent / "pipeline.py")
    show(UserWarning("camera extrinsics not refined: too few pairs"), UserWarning, ours, 368)
    assert capsys.readouterr().err == "gaitsam run: warning: camera extrinsics not refined: too few pairs\n"
    # Another library's warning keeps Python's own format (the default handler).
    show(DeprecationWarning("old"), DeprecationWarning, warnings.__file__, 1)
    assert len(calls) == 1 and capsys.readouterr().err == ""


def test_gdi_given_the_strides_of_gait_points_at_the_kinematics_beside_them(tmp_path, capsys):
    from gaitsam.io.opensim import write_coordinates
    from gaitsam.sim.simulate import simulate_session

    session = simulate_session("ideal", duration=6.0, seed=2)
    mot = tmp_path / "walk.mot"
    write_coordinates(mot, session.truth.t, session.truth.q)
    assert main(["gait", str(mot), "--out", str(tmp_path / "g")]) == 0
    capsys.readouterr()
    (line,) = failing(["gdi", str(tmp_path / "g" / "strides.csv"), "--out", str(tmp_path / "gdi.csv")], capsys)
    assert "strides.csv of `gaitsam gait`" in line and f"gaitsam gdi {tmp_path / 'g' / 'kinematics.csv'}" in line
    assert main(["gdi", str(tmp_path / "g" / "kinematics.csv"), "--out", str(tmp_path / "gdi.csv")]) == 0
