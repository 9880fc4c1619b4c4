"""No command deletes or overwrites what gaitsam did not write (issue 19, deliverable 1).

For every command that writes, a file or folder of someone else's is put where the
command would write, and the test checks the command refuses it (exit 2, a message
naming the path), before doing its work, and leaves it byte-identical; and that
``--overwrite`` replaces only a regular file the user named.  The writer's lock,
stale ``.partial`` folders, the permissions of results and ``--fresh`` are tested here
as well.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from gaitsam.cli import main
from gaitsam.io.atomic import (
    OutputError,
    atomic_directory,
    atomic_write_text,
    check_new_file,
    listed_in_manifest,
    lock_path,
    output_lock,
)
from gaitsam.results import verify_results
from gaitsam.session import Session
from test_results import TruthOffset, make_session, offset_method  # noqa: F401  (fixture)

OFFSET = "truth-offset"
THESIS = b"chapter 1: years of work that no program may delete\n"


@pytest.fixture(scope="module")
def session_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("safety") / "walk"
    make_session("walk", duration=2.0).save(folder)
    return folder


def foreign_folder(path: Path) -> Path:
    """A user's folder with a thesis in it (and a hidden file)."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "thesis.tex").write_bytes(THESIS)
    (path / ".notes").write_bytes(b"private\n")
    return path


def assert_untouched(folder: Path) -> None:
    assert (folder / "thesis.tex").read_bytes() == THESIS
    assert (folder / ".notes").read_bytes() == b"private\n"
    leftovers = [p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}.")]
    assert leftovers == [], leftovers


def refused(argv: list[str], capsys, *names: str) -> str:
    """Run the command, expect exit 2 and an error naming every one of ``names``."""
    capsys.readouterr()  # what earlier commands printed
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1, err  # one line
    for name in names:
        assert name in err, err
    return err


# ---------------------------------------------------------------------------- gaitsam run
@pytest.mark.usefixtures("offset_method")
def test_run_refuses_a_foreign_folder_before_estimating(session_folder, tmp_path, capsys):
    thesis = foreign_folder(tmp_path / "thesis")
    err = refused(["run", str(session_folder), "--method", OFFSET, "--out", str(thesis)], capsys, str(thesis))
    assert "not a gaitsam output" in err and "choose another output folder" in err
    assert TruthOffset.runs == []  # refused before the estimation
    assert_untouched(thesis)
    assert not lock_path(thesis).exists()


@pytest.mark.usefixtures("offset_method")
def test_run_out_dot_is_refused_at_once(session_folder, tmp_path, capsys, monkeypatch):
    cwd = foreign_folder(tmp_path / "work")
    monkeypatch.chdir(cwd)
    refused(["run", str(session_folder), "--method", OFFSET, "--out", "."], capsys, str(cwd))
    assert TruthOffset.runs == []
    assert_untouched(cwd)


@pytest.mark.usefixtures("offset_method")
def test_run_replaces_only_its_own_results_folder(session_folder, tmp_path, capsys):
    out = tmp_path / "res"
    argv = ["run", str(session_folder), "--method", OFFSET, "--out", str(out), "-q"]
    assert main(argv) == 0
    assert main(argv) == 0  # a gaitsam results folder is replaced
    assert verify_results(out) is None
    # A file someone added makes it not gaitsam's any more: kept, and the run refused.
    (out / "my_analysis.py").write_text("print('mine')\n")
    refused(argv, capsys, str(out), "my_analysis.py")
    assert (out / "my_analysis.py").read_text() == "print('mine')\n"
    # An empty folder is fine.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["run", str(session_folder), "--method", OFFSET, "--out", str(empty), "-q"]) == 0
    assert verify_results(empty) is None


@pytest.mark.usefixtures("offset_method")
def test_dot_files_inside_a_results_folder_are_in_the_manifest_or_refused(session_folder, tmp_path, capsys):
    out = tmp_path / "res"
    argv = ["run", str(session_folder), "--method", OFFSET, "--out", str(out), "-q"]
    assert main(argv) == 0
    (out / ".hidden").write_text("x")
    assert "differ from the manifest" in verify_results(out)
    refused(argv, capsys, ".hidden")


@pytest.mark.usefixtures("offset_method")
def test_a_second_writer_is_refused_with_the_other_writers_pid(session_folder, tmp_path, capsys):
    out = tmp_path / "res"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(
                f"""
                import sys, time
                from gaitsam.io.atomic import output_lock
                with output_lock({str(out)!r}):
                    print("locked", flush=True)
                    sys.stdin.readline()
                """
            ),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        err = refused(
            ["run", str(session_folder), "--method", OFFSET, "--out", str(out)],
            capsys,
            f"pid {holder.pid}",
            "another gaitsam process",
        )
        assert "host" in err
        assert TruthOffset.runs == []
    finally:
        holder.stdin.write("\n")
        holder.stdin.close()
        holder.wait(timeout=30)
    # Once it is gone, the next writer proceeds.
    assert main(["run", str(session_folder), "--method", OFFSET, "--out", str(out), "-q"]) == 0


def test_a_killed_writers_lock_and_partial_folder_do_not_block_the_next(tmp_path):
    out = tmp_path / "res"
    script = textwrap.dedent(
        f"""
        import os, signal
        from gaitsam.io.atomic import atomic_directory
        with atomic_directory({str(out)!r}) as tmp:
            (tmp / "half.txt").write_text("half")
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], check=False)
    assert result.returncode == -9
    stale = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    assert len(stale) == 1 and not out.exists()
    with atomic_directory(out) as tmp:
        (tmp / "whole.txt").write_text("whole")
    assert [p.name for p in tmp_path.iterdir()] == ["res"]  # stale partial and lock gone
    assert (out / "whole.txt").read_text() == "whole"


def test_a_crash_between_the_two_renames_puts_the_old_folder_back(tmp_path):
    out = tmp_path / "res"
    old = tmp_path / ".res.old-4242"
    old.mkdir()
    (old / "COMPLETE").write_text(json.dumps({"files": {"a.txt": "x"}}))
    (old / "a.txt").write_text("previous")
    with output_lock(out):
        from gaitsam.io.atomic import clean_stale

        clean_stale(out)
    assert (out / "a.txt").read_text() == "previous" and not old.exists()
    with atomic_directory(out, replaceable=listed_in_manifest("COMPLETE")) as tmp:
        (tmp / "b.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]


@pytest.mark.usefixtures("offset_method")
@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_results_follow_the_umask(session_folder, tmp_path, umask):
    old = os.umask(umask)
    try:
        out = tmp_path / "res"
        assert main(["run", str(session_folder), "--method", OFFSET, "--out", str(out), "-q"]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask
    for path in out.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path.name


def test_atomic_write_keeps_a_replaced_files_mode_and_refuses_to_clobber(tmp_path):
    path = tmp_path / "table.csv"
    atomic_write_text(path, "a\n")
    os.chmod(path, 0o640)
    atomic_write_text(path, "b\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o640 and path.read_text() == "b\n"
    with pytest.raises(OutputError, match="exists; pass --overwrite"):
        atomic_write_text(path, "c\n", overwrite=False)
    assert path.read_text() == "b\n"
    (tmp_path / "folder").mkdir()
    with pytest.raises(OutputError, match="not a regular file"):
        check_new_file(tmp_path / "folder", overwrite=True)


# ---------------------------------------------------------------------------- gaitsam compare / demo
def _study(tmp_path: Path, session: Path, output: str) -> Path:
    study = tmp_path / "study.toml"
    study.write_text(
        f'sessions = ["{session}"]\n[study]\nname = "safety"\noutput = "{output}"\nmetrics = ["joints"]\n'
        f'[[methods]]\nname = "{OFFSET}"\nlabel = "off1"\n',
        encoding="utf-8",
    )
    return study


@pytest.mark.parametrize("output", ["/", "~", "/home/someone", "/home"])
def test_a_study_output_at_the_root_or_a_home_folder_is_refused(session_folder, tmp_path, capsys, output):
    home = str(Path.home())
    study = _study(tmp_path, session_folder, output.replace("~", home))
    refused(["compare", str(study), "--no-report"], capsys, str(study), "output")


@pytest.mark.usefixtures("offset_method")
def test_fresh_on_a_foreign_output_deletes_nothing(session_folder, tmp_path, capsys):
    other = tmp_path / "other_project"
    foreign_folder(other / "results")
    (other / "results" / "walk").mkdir()
    (other / "results" / "walk" / "off1").mkdir()
    (other / "results" / "walk" / "off1" / "data.csv").write_text("1,2,3\n")
    study = _study(tmp_path, session_folder, "other_project")
    refused(["compare", str(study), "--fresh", "--threads", "--workers", "1", "--no-report"], capsys, str(other))
    assert_untouched(other / "results")
    assert (other / "results" / "walk" / "off1" / "data.csv").read_text() == "1,2,3\n"
    assert sorted(p.name for p in other.iterdir()) == ["results"]


@pytest.mark.usefixtures("offset_method")
def test_fresh_removes_only_what_the_ledger_records(session_folder, tmp_path, capsys):
    study = _study(tmp_path, session_folder, "out")
    argv = ["compare", str(study), "--threads", "--workers", "1", "--no-report", "-q"]
    assert main(argv) == 0
    out = tmp_path / "out"
    assert (out / "gaitsam-study.json").is_file()
    ledger = json.loads((out / "ledger" / "walk__off1.jsonl").read_text().splitlines()[-1])
    assert ledger["out"] == "results/walk/off1"
    # Files the study did not write, in its own folders.
    (out / "results" / "walk" / "mine.txt").write_text("mine")
    foreign_folder(out / "results" / "unlisted")
    (out / "ledger" / "README").write_text("my notes on the ledger")
    before = (out / "results" / "walk" / "off1" / "COMPLETE").read_text()
    runs = len(TruthOffset.runs)
    assert main([*argv, "--fresh"]) == 0
    assert len(TruthOffset.runs) == runs + 1  # the pair was rerun
    assert (out / "results" / "walk" / "off1" / "COMPLETE").read_text() != before
    assert (out / "results" / "walk" / "mine.txt").read_text() == "mine"
    assert_untouched(out / "results" / "unlisted")
    assert (out / "ledger" / "README").read_text() == "my notes on the ledger"


def test_fresh_keeps_a_recorded_results_folder_someone_added_files_to(tmp_path):
    from gaitsam.study.runner import remove_recorded_results

    out = tmp_path / "out"
    folder = out / "results" / "walk" / "A"
    folder.mkdir(parents=True)
    (folder / "COMPLETE").write_text(json.dumps({"files": {"q.csv": "0"}}))
    (folder / "q.csv").write_text("q")
    (folder / "extra.txt").write_text("mine")
    (out / "ledger").mkdir()
    (out / "ledger" / "walk__A.jsonl").write_text(
        json.dumps({"event": "done", "pair": "walk/A"})
        + "\n"
        + json.dumps({"event": "done", "pair": "x/y", "out": "../../elsewhere"})
        + "\n"
    )
    (tmp_path / "elsewhere").mkdir()
    removed, kept = remove_recorded_results(out)
    assert removed == [] and "extra.txt" in kept[0]
    assert (folder / "extra.txt").read_text() == "mine" and (tmp_path / "elsewhere").is_dir()


def test_demo_refuses_a_foreign_output_before_any_work(tmp_path, capsys):
    thesis = foreign_folder(tmp_path / "thesis")
    refused(["demo", "--out", str(thesis)], capsys, str(thesis), "not a gaitsam study output")
    assert_untouched(thesis)


# ---------------------------------------------------------------------------- commands writing files
def existing(path: Path, text: str = "someone's file\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_gdi_and_gdi_basis_refuse_an_existing_file_unless_overwrite(repo_root, tmp_path, capsys):
    controls = repo_root / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv"
    out = existing(tmp_path / "gdi.csv")
    refused(["gdi", str(controls), "--out", str(out)], capsys, str(out), "--overwrite")
    assert out.read_text() == "someone's file\n"
    assert main(["gdi", str(controls), "--out", str(out), "--overwrite"]) == 0
    assert out.read_text().startswith("SessionID,Side,StrideID,GDI")
    basis = existing(tmp_path / "basis.json")
    refused(["gdi-basis", str(controls), "--out", str(basis)], capsys, str(basis))
    assert basis.read_text() == "someone's file\n"


def test_gait_out_replaces_only_its_own_folder(repo_root, tmp_path, capsys):
    from gaitsam.sim.simulate import simulate_session

    mot = tmp_path / "walk.mot"
    session = simulate_session("ideal", duration=6.0, seed=2)
    from gaitsam.io.opensim import write_coordinates

    write_coordinates(mot, session.truth.t, session.truth.q)
    thesis = foreign_folder(tmp_path / "thesis")
    for extra in ([], ["--overwrite"]):
        err = refused(["gait", str(mot), "--out", str(thesis), *extra], capsys, str(thesis))
        assert "pass --overwrite" not in err  # someone else's folder: --overwrite would not help
    assert_untouched(thesis)
    out = tmp_path / "gait"
    assert main(["gait", str(mot), "--out", str(out)]) == 0
    capsys.readouterr()
    # gaitsam's own folder: the refusal says how to replace it.
    refused(["gait", str(mot), "--out", str(out)], capsys, str(out), "pass --overwrite")
    assert main(["gait", str(mot), "--out", str(out), "--overwrite"]) == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["calibrate", "imu", "rec.csv", "--out", "{out}"],
        ["calibrate", "unit", "--unit", "heel_r", "--dynamic", "d", "--static", "s", "--out", "{out}"],
        ["calibrate", "subject", "--landmarks", "l.csv", "--static", "s", "--out", "{out}"],
        ["camera-calibrate", "board.jpg", "--board", "5x7,0.04,0.02,DICT_6X6_250", "--out", "{out}"],
        [
            "world-frame",
            "floor.jpg",
            "--camera",
            "cam.yaml",
            "--floor-id",
            "0",
            "--floor-size",
            "0.2",
            "--out",
            "{out}",
        ],
        ["model", "--urdf", "{out}"],
        ["model", "--write-default-subject", "{out}"],
    ],
    ids=["calibrate-imu", "calibrate-unit", "calibrate-subject", "camera-calibrate", "world-frame", "urdf", "subject"],
)
def test_file_writers_refuse_an_existing_file_before_reading_anything(tmp_path, capsys, argv):
    out = existing(tmp_path / "existing.toml")
    refused([a.replace("{out}", str(out)) for a in argv], capsys, str(out), "--overwrite")
    assert out.read_text() == "someone's file\n"


def test_model_overwrite_replaces_the_named_file(tmp_path, capsys):
    out = existing(tmp_path / "subject.toml")
    assert main(["model", "--write-default-subject", str(out), "--overwrite"]) == 0
    assert "[units.sacrum]" in out.read_text()


def test_world_frame_updates_the_camera_in_place_only_when_asked(tmp_path, capsys):
    camera = existing(tmp_path / "cam.yaml")
    argv = ["world-frame", "floor.jpg", "--camera", str(camera), "--floor-id", "0", "--floor-size", "0.2"]
    refused(argv, capsys, str(camera), "--overwrite", "--out")
    assert camera.read_text() == "someone's file\n"


def test_detect_refuses_an_existing_marker_stream_and_keeps_the_rest_of_the_session(session_folder, tmp_path, capsys):
    import shutil

    session_dir = tmp_path / "walk"
    shutil.copytree(session_folder, session_dir)
    argv = ["detect", "cam0.mp4", "--cameras", "cam0.yaml", "--bracelets", "b.toml", "--session", str(session_dir)]
    markers = (session_dir / "markers.csv").read_bytes()
    refused(argv, capsys, str(session_dir / "markers.csv"), "--overwrite")
    assert (session_dir / "markers.csv").read_bytes() == markers
    # What --overwrite does: only the marker file and session.toml's [cameras] change.
    (session_dir / "videos").mkdir()
    (session_dir / "videos" / "cam0.mp4").write_bytes(b"video")
    session = Session.load(session_dir)
    session.markers = session.markers.select(session.markers.frame % 2 == 0)
    session.update_markers(session_dir)
    assert (session_dir / "videos" / "cam0.mp4").read_bytes() == b"video"
    assert len(Session.load(session_dir).markers) == len(session.markers)


def test_simulate_replaces_only_a_session_folder_and_only_when_asked(tmp_path, capsys):
    thesis = foreign_folder(tmp_path / "thesis")
    for extra in ([], ["--overwrite"]):
        refused(["simulate", "--preset", "ideal", "--duration", "1", "--out", str(thesis), *extra], capsys, str(thesis))
    assert_untouched(thesis)
    out = tmp_path / "sim"
    argv = ["simulate", "--preset", "ideal", "--duration", "1", "--out", str(out)]
    assert main(argv) == 0
    refused(argv, capsys, str(out))
    assert main([*argv, "--overwrite"]) == 0
    (out / "videos").mkdir()
    (out / "videos" / "cam.mp4").write_bytes(b"video")
    refused([*argv, "--overwrite"], capsys, "videos/cam.mp4")
    assert (out / "videos" / "cam.mp4").read_bytes() == b"video"


@pytest.mark.usefixtures("offset_method")
def test_report_refuses_an_existing_report_unless_overwrite(session_folder, tmp_path, capsys):
    res = tmp_path / "res"
    assert main(["run", str(session_folder), "--method", OFFSET, "--out", str(res), "-q"]) == 0
    html = existing(tmp_path / "mine.html")
    refused(["report", str(res), "--out", str(html), "--no-svg"], capsys, str(html))
    assert html.read_text() == "someone's file\n"
    figures = tmp_path / "new_figures"
    existing(figures / "fig.png")
    refused(["report", str(res), "--out", str(tmp_path / "new.html"), "--no-svg"], capsys, str(figures))
    from gaitsam.cli.report import check_report_destination

    assert check_report_destination(html, overwrite=True) == html  # what --overwrite lets through
