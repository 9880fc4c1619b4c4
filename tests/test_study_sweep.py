"""A simulator sweep with the real EKFs on a process-based LocalCluster (slow: a few real estimates)."""

from __future__ import annotations

import re

import pytest

from gaitsam.estimators.registry import available_methods
from gaitsam.study import load_study, run_study
from gaitsam.study.runner import read_ledger

SWEEP = """
[study]
name = "sweep"
output = "out"
metrics = ["joints", "strides", "gdi"]

[sweep]
presets = ["paper2021"]
seeds = [11, 12]
duration = 3.0

[[methods]]
name = "ekf-ca"
label = "EKF-CA"

[[methods]]
name = "ekf-fs"
label = "EKF-FS"
"""


@pytest.mark.slow
def test_sweep_simulates_once_and_fills_tables(tmp_path):
    if not {"ekf-ca", "ekf-fs"} <= set(available_methods()):
        pytest.skip("the EKFs are not installed yet")
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP, encoding="utf-8")
    spec = load_study(path)
    outcome = run_study(spec, n_workers=2)
    assert sorted(outcome.done) == sorted(f"paper2021_s{s}/{m}" for s in (11, 12) for m in ("EKF-CA", "EKF-FS"))
    for name in ("paper2021_s11", "paper2021_s12"):
        assert (spec.output / "sessions" / name / "session.toml").is_file()
    table = (spec.output / "tables" / "table_i.md").read_text()
    mean = next(line for line in table.splitlines() if line.startswith("| Mean (angle)"))
    # Two sessions per method: mean ± SD in both RMSD columns; two pairs are too few for a p-value
    # (MIN_PAIRS_FOR_P_VALUE), so the comparison's cell says so with a dash rather than a number.
    assert len(re.findall(r"\d+\.\d\d ± \d+\.\d\d", mean)) == 4
    assert mean.endswith("| — |"), mean
    # Resuming simulates nothing and runs nothing.
    again = run_study(spec, n_workers=2)
    assert len(again.skipped) == 4 and not again.done
    for pair in again.pairs:
        assert [e["event"] for e in read_ledger(pair.ledger)] == ["start", "done"]


STUDY = """
sessions = ["s1", "s2"]

[study]
name = "killed"
output = "out"
metrics = ["joints"]

[[methods]]
name = "ekf-ca"

[[methods]]
name = "ekf-fs"
"""


@pytest.mark.slow
def test_compare_killed_with_sigkill_resumes_without_losing_or_repeating_a_pair(tmp_path):
    """`gaitsam compare` killed outright (its whole process group, as a cancelled job is), then rerun."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from gaitsam.sim.simulate import simulate_session

    if not {"ekf-ca", "ekf-fs"} <= set(available_methods()):
        pytest.skip("the EKFs are not installed yet")
    for k, name in enumerate(("s1", "s2")):
        simulate_session("paper2021", duration=3.0, seed=20 + k, name=name).save(tmp_path / name)
    path = tmp_path / "study.toml"
    path.write_text(STUDY, encoding="utf-8")
    gaitsam = str(Path(sys.executable).with_name("gaitsam"))
    proc = subprocess.Popen(
        [gaitsam, "compare", str(path), "--workers", "1", "--no-report"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    for line in proc.stdout:
        if "done:" in line:  # the first pair is complete: kill everything now
            os.killpg(proc.pid, signal.SIGKILL)
            break
    proc.wait(timeout=60)
    spec = load_study(path)
    outcome = run_study(spec, n_workers=1)
    assert outcome.skipped and outcome.done and not outcome.failed  # killed halfway: both kinds
    assert sorted(outcome.skipped + outcome.done) == sorted(p.key for p in outcome.pairs)
    for pair in outcome.pairs:
        events = [e["event"] for e in read_ledger(pair.ledger)]
        # Each pair completed exactly once; a pair cut by the kill shows one extra "start".
        assert events.count("done") == 1, (pair.key, events)
        assert events[-1] == "done"


def test_distinct_subjects_sweep_walks_one_real_subject_per_seed(tmp_path):
    from gaitsam.session import Session
    from gaitsam.study import StudyError
    from gaitsam.study.protocol import distinct_subject_of_seed, subject_of
    from gaitsam.study.runner import simulate_sweep_session

    path = tmp_path / "distinct.toml"
    path.write_text(SWEEP.replace("duration = 3.0", "duration = 1.0\ndistinct_subjects = true"), encoding="utf-8")
    sweep = load_study(path).sweep
    names = [name for *_, name in sweep.session_names()]
    assert names == [f"paper2021_{distinct_subject_of_seed(s)[0]}_s{s}" for s in (11, 12)]
    _, subject, seed, name = sweep.session_names()[1]
    folder = simulate_sweep_session(sweep, "paper2021", subject, seed, str(tmp_path / name))
    session = Session.load(folder)
    expected, motion = distinct_subject_of_seed(12)
    assert subject_of(session) == expected and session.metadata["motion_source"].endswith(motion.split("/")[-1])
    path.write_text(SWEEP.replace("duration = 3.0", 'distinct_subjects = "yes"'), encoding="utf-8")
    with pytest.raises(StudyError, match="distinct_subjects = 'yes': give true or false"):
        load_study(path)
