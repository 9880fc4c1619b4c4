"""Paths stay in the session folder, and every file a result depends on is in its input key (issue 19, item 5)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from gaitsam.results import RunResults, dependency_checksums, pair_input_key
from gaitsam.session import Session, SessionError, session_files, session_input_checksums
from test_results import make_session, offset_method  # noqa: F401  (fixture)

OFFSET = "truth-offset"


@pytest.fixture
def session_folder(tmp_path) -> Path:
    folder = tmp_path / "trials" / "walk"
    make_session("walk", duration=2.0).save(folder)
    return folder


def set_subject(folder: Path, name: str, *, allow: bool = False) -> None:
    toml = folder / "session.toml"
    text = toml.read_text().replace('subject = "subject.toml"', f"subject = {name!r}", 1)
    if allow:
        text = text.replace("[session]\n", "[session]\nallow_external_files = true\n", 1)
    toml.write_text(text)


@pytest.mark.parametrize("name", ["../subject.toml", "/etc/passwd", "link.toml"])
def test_a_path_out_of_the_session_folder_is_refused(session_folder, name):
    shutil.copy(session_folder / "subject.toml", session_folder.parent / "subject.toml")
    os.symlink(session_folder.parent / "subject.toml", session_folder / "link.toml")  # points out
    set_subject(session_folder, name)
    with pytest.raises(SessionError, match=r"\[session\] subject = .* points outside the session folder") as info:
        Session.load(session_folder)
    assert "allow_external_files = true" in str(info.value)


def test_an_explicit_option_lets_a_session_read_a_shared_file(session_folder):
    shared = session_folder.parent / "subject.toml"
    shutil.copy(session_folder / "subject.toml", shared)
    set_subject(session_folder, "../subject.toml", allow=True)
    session = Session.load(session_folder)
    assert session.source_files["subject"].resolve() == shared.resolve()
    checksums = session_input_checksums(session_folder)
    assert str(shared.resolve()) in checksums and "subject.toml" not in checksums


def test_allow_external_files_must_be_a_boolean(session_folder):
    toml = session_folder / "session.toml"
    toml.write_text(toml.read_text().replace("[session]\n", '[session]\nallow_external_files = "yes"\n', 1))
    with pytest.raises(SessionError, match="allow_external_files = 'yes'; write true or false"):
        session_files(session_folder)


def test_the_input_key_covers_the_files_read_and_only_those(session_folder):
    key = pair_input_key(session_folder, OFFSET)
    (session_folder / "videos").mkdir()
    (session_folder / "videos" / "cam0.mp4").write_bytes(b"a video the session does not read")
    (session_folder / "notes.txt").write_text("subject felt fine")
    assert pair_input_key(session_folder, OFFSET) == key
    imu = session_folder / "imu_heel_r.csv"
    lines = imu.read_text().splitlines()
    imu.write_text("\n".join(lines[:-1]) + "\n")  # one sample less
    assert pair_input_key(session_folder, OFFSET) != key


def test_a_preset_and_the_reference_data_are_dependencies():
    deps = dependency_checksums("batch-fast", None, gait=True)
    assert set(deps) == {"preset/batch-fast.toml", "data/gdi_basis_fukuchi2018.json", "data/Schwartz2008.json"}
    # Every named method reads its preset; a config file given replaces it.
    assert set(dependency_checksums("batch", None, gait=False)) == {"preset/batch.toml"}
    assert dependency_checksums("batch", Path(__file__), gait=False) == {}


@pytest.mark.usefixtures("offset_method")
def test_a_changed_external_file_invalidates_a_study_pair(session_folder, tmp_path, capsys):
    from gaitsam.cli import main

    shared = session_folder.parent / "subject.toml"
    shutil.copy(session_folder / "subject.toml", shared)
    set_subject(session_folder, "../subject.toml", allow=True)
    study = tmp_path / "study.toml"
    study.write_text(
        f'sessions = ["{session_folder}"]\n[study]\nname = "ext"\noutput = "out"\nmetrics = ["joints"]\n'
        f'[[methods]]\nname = "{OFFSET}"\nlabel = "off"\n'
    )
    argv = ["compare", str(study), "--threads", "--workers", "1", "--no-report"]
    assert main(argv) == 0
    assert main(argv) == 0
    assert "0 run, 1 skipped" in capsys.readouterr().out
    shared.write_text(shared.read_text().replace('name = "', 'name = "edited ', 1))
    assert main(argv) == 0
    assert "1 run, 0 skipped" in capsys.readouterr().out
    provenance = RunResults.load(tmp_path / "out" / "results" / "walk" / "off").provenance
    assert str(shared.resolve()) in provenance["inputs"]["files_sha256"]
