"""Studies on a Dask LocalCluster: tables with known answers, kill-and-resume, failing pairs.

The estimator is the ``truth-offset`` test double of ``test_results`` (truth plus a
known angular offset per session), so Table I's values are exact: method A is off
by 1° on session 0 and 2° on session 1 (RMSD 1.5 ± 0.71°), method B by 3° on both.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from gaitsam.study import StudyError, connect, load_study, read_ledger, run_study
from test_results import TruthOffset, make_session, offset_method  # noqa: F401  (fixture)


class Killed(Exception):
    """Stands for the study process being stopped halfway."""


STUDY = """
sessions = ["sessions/walk01", "sessions/walk02"]

[study]
name = "offsets"
output = "out"
skip_s = 0.0
metrics = ["joints", "strides"]

[[methods]]
name = "truth-offset"
label = "A"
overrides = {{ offset_deg = 1.0, per_session_deg = 1.0{fail} }}

[[methods]]
name = "truth-offset"
label = "B"
overrides = {{ offset_deg = 3.0 }}
"""


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("study")
    for i, name in enumerate(("walk01", "walk02")):
        s = make_session(name, duration=3.0, phase=0.3 * i)
        s.metadata["index"] = i
        s.save(root / "sessions" / name)
    return root


@pytest.fixture(scope="module")
def client():
    c = connect(n_workers=2, processes=False)
    yield c
    cluster = c.cluster
    c.close()
    cluster.close()


def write_study(root: Path, tmp_path: Path, fail: str = "") -> Path:
    """The study file in ``tmp_path`` pointing at the shared session folders."""
    for name in ("walk01", "walk02"):
        link = tmp_path / "sessions" / name
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            link.symlink_to(root / "sessions" / name)
    path = tmp_path / "study.toml"
    path.write_text(STUDY.format(fail=f', fail_on = "{fail}"' if fail else ""), encoding="utf-8")
    return path


@pytest.mark.usefixtures("offset_method")
def test_study_kill_and_resume_loses_no_pair_and_runs_none_twice(sessions, tmp_path, client):
    spec = load_study(write_study(sessions, tmp_path))
    assert [m.label for m in spec.methods] == ["A", "B"]

    def kill_after_two(result, outcome):
        if len(outcome.done) == 2:
            raise Killed

    with pytest.raises(Killed):
        run_study(spec, client=client, on_pair_done=kill_after_two)
    first = len(TruthOffset.runs)
    assert 2 <= first < 4  # stopped halfway: the pairs in flight finished, nothing else started

    outcome = run_study(spec, client=client)
    assert len(outcome.skipped) == first
    assert len(outcome.done) == 4 - first and not outcome.failed
    assert sorted(outcome.skipped + outcome.done) == sorted(p.key for p in outcome.pairs)
    # Every pair ran exactly once over both runs: estimator calls and the ledgers agree.
    assert sorted(TruthOffset.runs) == sorted((s, "truth-offset") for s in ("walk01", "walk02") for _ in "AB")
    for pair in outcome.pairs:
        events = [e["event"] for e in read_ledger(pair.ledger)]
        assert events == ["start", "done"], pair.key

    # A third run has nothing to do.
    again = run_study(spec, client=client)
    assert len(again.skipped) == 4 and not again.done
    assert len(TruthOffset.runs) == 4

    table = (spec.output / "tables" / "table_i.md").read_text()
    hip = next(line for line in table.splitlines() if line.startswith("| Hip Flex./Ext."))
    cells = [c.strip() for c in hip.strip("|").split("|")]
    assert cells[2] == "1.50 ± 0.71"  # A: 1° and 2°
    assert cells[3] == "1.00 ± 0.00"  # CC of an offset copy
    assert cells[4] == "3.00 ± 0.00"  # B: 3° and 3°
    assert "Translation Y" in table and "Mean (angle)" in table
    csv = (spec.output / "tables" / "table_i.csv").read_text().splitlines()
    assert csv[0].startswith("row,group,unit,method,n_sessions,rmsd_mean")
    row = next(line for line in csv if line.startswith("Hip Flex./Ext.,angle,deg,A,"))
    assert float(row.split(",")[5]) == pytest.approx(1.5, abs=1e-9)
    assert float(row.split(",")[6]) == pytest.approx(np.std([1.0, 2.0], ddof=1), abs=1e-9)
    tex = (spec.output / "tables" / "table_i_tests.tex").read_text()
    assert r"\begin{tabular}" in tex and "A vs B" in tex
    # Table II (the paper's): per-subject stride errors of the raw markers and both methods, the
    # reference's GDI column; each session is its own subject.
    t2 = (spec.output / "tables" / "table_ii.md").read_text()
    header = next(line for line in t2.splitlines() if line.startswith("|  |"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["", "raw markers", "A", "B", "reference"]
    rmsd = next(line for line in t2.splitlines() if line.startswith("| stride RMSD R (cm)"))
    assert re.search(r"\| \d+\.\d\d ± \d+\.\d\d \| \d+\.\d\d ± \d+\.\d\d \|", rmsd)  # mean ± SD over 2 subjects
    assert "over the 2 subject(s)" in t2
    # Table III: with 2 subjects no p-value is printed, and the note says why.
    t3 = (spec.output / "tables" / "table_iii.md").read_text()
    row = next(line for line in t3.splitlines() if line.startswith("| A / B"))
    assert "*" not in t3.split("**")[2].split("_")[0] and "| — |" in row
    assert "p-values need at least 3 pairs" in t3 and "from 8 pairs on" in t3


@pytest.mark.usefixtures("offset_method")
def test_failing_pair_is_recorded_and_does_not_stop_the_study(sessions, tmp_path, client):
    spec = load_study(write_study(sessions, tmp_path, fail="walk02"))
    outcome = run_study(spec, client=client)
    assert outcome.failed == ["walk02/A"]
    assert "deliberate failure on walk02" in outcome.errors["walk02/A"]
    assert sorted(outcome.done) == ["walk01/A", "walk01/B", "walk02/B"]
    err = spec.output / "results" / "walk02" / "A.error.json"
    assert "deliberate failure" in err.read_text()
    assert not (spec.output / "results" / "walk02" / "A").exists()
    runs = (spec.output / "tables" / "runs.md").read_text()
    assert "walk02/A: failed" in runs
    # Fixing A's config changes A's input key: both A pairs rerun, the B pairs are skipped,
    # and the error record goes away.
    spec_ok = load_study(write_study(sessions, tmp_path))
    outcome = run_study(spec_ok, client=client)
    assert sorted(outcome.done) == ["walk01/A", "walk02/A"]
    assert sorted(outcome.skipped) == ["walk01/B", "walk02/B"]
    assert not err.exists()


@pytest.mark.usefixtures("offset_method")
def test_study_file_errors_name_the_field(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[study]\nname = "x"\nsessions = ["a"]\n[[methods]]\nname = "batch"\n')
    with pytest.raises(StudyError, match=r"\[study\] sessions: unknown field \(put `sessions"):
        load_study(path)
    path.write_text('sessions = ["nowhere"]\n[[methods]]\nname = "batch"\n')
    with pytest.raises(StudyError, match=r"sessions\[0\] = 'nowhere'.*not a session folder"):
        load_study(path)
    path.write_text('[sweep]\npresets = ["paper2021"]\n[[methods]]\nname = "kalman"\n')
    with pytest.raises(StudyError, match=r"name = 'kalman' is not an estimator"):
        load_study(path)
    path.write_text('[sweep]\npresets = ["paper2021"]\nseeds = ["one"]\n[[methods]]\nname = "batch"\n')
    with pytest.raises(StudyError, match=r"seeds = \['one'\]: give a list of integers"):
        load_study(path)
    path.write_text('[sweep]\npresets = ["paper2021"]\nsubjects = ["nobody.toml"]\n[[methods]]\nname = "batch"\n')
    with pytest.raises(StudyError, match=r"subjects\[0\] = 'nobody.toml'.*not found"):
        load_study(path)
    # A misspelt preset is the file's mistake, found before any output folder exists.
    path.write_text('[sweep]\npresets = ["paper2O21"]\n[[methods]]\nname = "batch"\n')
    with pytest.raises(StudyError, match=r"presets: 'paper2O21' is neither a simulator preset \(ideal, paper2021"):
        load_study(path)


@pytest.mark.usefixtures("offset_method")
def test_study_on_an_existing_scheduler_by_address(sessions, tmp_path):
    from distributed import LocalCluster

    # A scheduler reached over TCP, as `--scheduler tcp://HOST:PORT` does for a SLURM/dask-jobqueue cluster.
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", dashboard_address=":0") as c:
        assert c.scheduler_address.startswith("tcp://")
        spec = load_study(write_study(sessions, tmp_path))
        outcome = run_study(spec, scheduler=c.scheduler_address)
        assert sorted(outcome.done) == ["walk01/A", "walk01/B", "walk02/A", "walk02/B"]
        # The study closed its own client only: the cluster is still there for the next study.
        assert c.scheduler.status.name == "running"


def _square(x: int) -> int:
    return x * x


def test_evaluate_on_cluster_keeps_item_order(client):
    from gaitsam.study import evaluate_on_cluster

    assert evaluate_on_cluster(_square, [3, 1, 2, 10], client=client) == [9, 1, 4, 100]
