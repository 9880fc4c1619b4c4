"""Plausibility before certification (issue 19, deliverable 3).

Known answers: the valid simulated presets and the shipped sample pass every check
with no warning; each malformed input of the issue is refused where it must be (at
load, or before the estimation) or warned about; an estimate outside the anatomical
ranges or away from its markers is written but flagged, never certified.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gaitsam.checks import InputCheckError, check_inputs, check_outputs, require_estimable
from gaitsam.cli import main
from gaitsam.conventions import COORDINATE_INDEX
from gaitsam.pipeline import write
from gaitsam.results import FLAGGED_FILE, MANIFEST_FILE, RunResults, verify_results
from gaitsam.session import Session, SessionError
from gaitsam.trajectory import Trajectory
from malformed import CASES, copy_session
from test_results import make_session, offset_method  # noqa: F401  (fixture)

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"
OFFSET = "truth-offset"  # the test double of test_results


@pytest.fixture(scope="module")
def sample() -> Session:
    return Session.load(SAMPLE)


# ---------------------------------------------------------------------------- valid inputs pass cleanly
def test_the_sample_passes_every_input_check_without_a_warning(sample):
    report = check_inputs(sample)
    assert report.problems == [] and report.warnings == []
    assert 0.9 < report.measured["sacrum_heel_r_distance_m"] < 1.1
    assert all(report.measured[f"gravity_angle_deg/{u}"] < 30 for u in sample.imu)


@pytest.mark.parametrize("preset", ["ideal", "hard"])  # paper2021 is the sample's
def test_valid_presets_pass_every_input_check(preset):
    from gaitsam.sim.simulate import simulate_session

    report = check_inputs(simulate_session(preset, duration=6.0, seed=1))
    assert report.problems == [] and report.warnings == [], report.as_dict()


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["ideal", "paper2021", "hard"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_valid_presets_pass_every_input_check_on_long_trials(preset, seed):
    from gaitsam.sim.simulate import simulate_session

    report = check_inputs(simulate_session(preset, duration=20.0, seed=seed))
    assert report.problems == [] and report.warnings == [], report.as_dict()


def test_the_truth_of_the_sample_passes_the_output_checks(sample):
    truth = Trajectory(t=sample.truth.t, q=sample.truth.q, method="truth")
    report = check_outputs(truth, sample)
    assert report.problems == []
    # The calibrated subject differs from the true one by a few millimetres at the markers.
    assert all(v < 0.05 for k, v in report.measured.items() if k.startswith("marker_residual"))


# ---------------------------------------------------------------------------- the malformed inputs of the issue
@pytest.mark.parametrize("case", sorted(CASES))
def test_each_malformed_input_is_stopped_where_it_must_be(case, tmp_path):
    make, where, phrase = CASES[case]
    folder = copy_session(SAMPLE, tmp_path / case)
    make(folder)
    if where == "load":
        with pytest.raises(SessionError) as info:
            Session.load(folder)
        assert phrase in str(info.value), str(info.value)
        return
    session = Session.load(folder)
    report = check_inputs(session)
    if where == "inputs":
        assert any(phrase in p for p in report.problems), report.as_dict()
        with pytest.raises(InputCheckError):
            require_estimable(session)
    else:
        assert report.problems == [] and any(phrase in w for w in report.warnings), report.as_dict()


def test_run_refuses_impossible_inputs_before_estimating(tmp_path, capsys):
    folder = copy_session(SAMPLE, tmp_path / "walk")
    CASES["quaternions_scalar_last"][0](folder)
    out = tmp_path / "res"
    assert main(["run", str(folder), "--method", "ekf-fs", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "scalar-last" in err and "markers.csv" in err and "qw,qx,qy,qz" in err
    assert not out.exists()


@pytest.mark.usefixtures("offset_method")
def test_a_degraded_input_is_warned_on_the_terminal_and_in_the_results(tmp_path, capsys):
    folder = tmp_path / "walk"
    make_session("walk", duration=6.0).save(folder)
    CASES["imu_covering_two_seconds"][0](folder)
    out = tmp_path / "res"
    assert main(["run", str(folder), "--method", OFFSET, "--out", str(out), "-q"]) == 0
    assert "warning:" in capsys.readouterr().err
    warnings = RunResults.load(out).diagnostics["input_checks"]["warnings"]
    assert any("covers 2.0 s of the 6.0 s" in w for w in warnings), warnings


def test_a_fifo_as_markers_csv_does_not_hang(tmp_path):
    import subprocess
    import sys

    folder = copy_session(SAMPLE, tmp_path / "walk")
    CASES["markers_fifo"][0](folder)
    code = f"from gaitsam.session import Session; Session.load({str(folder)!r})"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 1 and "FIFO" in result.stderr


# ---------------------------------------------------------------------------- absurd estimates are flagged
@pytest.mark.parametrize(
    ("edit", "phrase"),
    [
        (lambda q: q[:, COORDINATE_INDEX["knee_angle_r"]].__iadd__(np.deg2rad(76508.0)), "knee_angle_r reaches"),
        (lambda q: q[:, COORDINATE_INDEX["hip_rotation_l"]].__iadd__(np.deg2rad(243.0)), "hip_rotation_l reaches"),
        (lambda q: q[:, COORDINATE_INDEX["pelvis_tx"]].__iadd__(1.5), "misses unit"),
        (lambda q: q.__setitem__((5, 3), np.nan), "NaN or infinite"),
    ],
    ids=["76508deg", "243deg", "1.5m-off", "nan"],
)
def test_absurd_estimates_fail_the_output_checks(sample, edit, phrase):
    q = sample.truth.q.copy()
    edit(q)
    report = check_outputs(Trajectory(t=sample.truth.t, q=q), sample)
    assert any(phrase in p for p in report.problems), report.problems


@pytest.mark.usefixtures("offset_method")
def test_a_flagged_result_is_written_but_not_certified(tmp_path, capsys):
    folder = tmp_path / "walk"
    make_session("walk", duration=3.0).save(folder)
    out = tmp_path / "res"
    # The test double returns the truth plus 200° on every angle: no human joint goes there.
    code = main(["run", str(folder), "--method", OFFSET, "--set", "offset_deg=200", "--out", str(out)])
    assert code == 1
    err = capsys.readouterr().err
    assert "FLAGGED: hip_flexion_r reaches" in err and "not certified" in err
    reasons = json.loads((out / FLAGGED_FILE).read_text())["reasons"]
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    assert manifest["flagged"] == reasons and FLAGGED_FILE in manifest["files"]
    assert verify_results(out).startswith(f"{out}: flagged, not certified: ")
    assert verify_results(out, allow_flagged=True) is None
    assert RunResults.load(out).flagged == reasons
    # Removing the FLAGGED file does not make it certified: the manifest no longer matches.
    (out / FLAGGED_FILE).unlink()
    assert "differ from the manifest" in verify_results(out)


def test_write_flags_an_estimate_that_misses_its_markers(sample, tmp_path):
    q = sample.truth.q.copy()
    q[:, COORDINATE_INDEX["pelvis_ty"]] += 1.2  # floating above the markers
    out = write(tmp_path / "res", Trajectory(t=sample.truth.t, q=q, method="x"), sample, method="x")
    assert "misses unit sacrum's central marker" in verify_results(out)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["markers_in_millimetres", "acc_in_milli_g", "quaternions_scalar_last"])
@pytest.mark.parametrize("method", ["ekf-fs", "batch"])
def test_real_estimators_on_malformed_inputs_are_never_certified(case, method, tmp_path, sample, monkeypatch):
    """Even with the input checks out of the way, the output checks stop the absurd results of the issue
    (76 508° from millimetres, 969° from milli-g, 243° from scalar-last quaternions)."""
    import dataclasses

    from gaitsam.estimators.registry import make_estimator

    session = dataclasses.replace(sample)
    if case == "markers_in_millimetres":
        session.markers = dataclasses.replace(sample.markers, position=sample.markers.position * 1000.0)
        session.markers.alt_position = sample.markers.alt_position * 1000.0
    elif case == "acc_in_milli_g":
        session.imu = {u: dataclasses.replace(s, acc=s.acc * 1000.0 / 9.81) for u, s in sample.imu.items()}
    else:
        session.markers = dataclasses.replace(sample.markers, quaternion=sample.markers.quaternion[:, [1, 2, 3, 0]])
    overrides = {"batch.compute_covariance": False} if method == "batch" else None
    try:
        trajectory = make_estimator(method, None, overrides).estimate(session)
    except Exception as e:  # an estimator may also give up: then nothing is certified either
        pytest.skip(f"{method} refused to estimate {case}: {type(e).__name__}: {e}")
    out = write(tmp_path / "res", trajectory, session, method=method)
    problem = verify_results(out)
    assert problem is not None and "flagged" in problem, problem


@pytest.mark.usefixtures("offset_method")
def test_compare_reports_a_flagged_pair_and_keeps_its_numbers_with_a_note(tmp_path, capsys):
    folder = tmp_path / "walk"
    make_session("walk", duration=3.0).save(folder)
    study = tmp_path / "study.toml"
    study.write_text(
        f'sessions = ["{folder}"]\n[study]\nname = "flags"\noutput = "out"\nmetrics = ["joints"]\n'
        f'[[methods]]\nname = "{OFFSET}"\nlabel = "ok"\n'
        f'[[methods]]\nname = "{OFFSET}"\nlabel = "absurd"\noverrides = {{ offset_deg = 200.0 }}\n'
    )
    argv = ["compare", str(study), "--threads", "--workers", "1", "--no-report"]
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert "1 flagged" in captured.out and "FLAGGED: walk/absurd: " in captured.err
    assert "walk/ok" not in captured.err
    runs = (tmp_path / "out" / "tables" / "runs.md").read_text()
    assert "walk/absurd: flagged, not certified" in runs
    assert main(argv) == 1  # resumed: skipped, and still not a success
    assert "0 run, 2 skipped" in capsys.readouterr().out
