"""``gaitsam run`` offline and ``--follow``, ``gaitsam report`` and ``gaitsam compare`` from the command line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from gaitsam.cli import main
from gaitsam.cli.run import parse_overrides
from gaitsam.estimators.registry import available_methods
from gaitsam.pipeline import latency_statistics
from gaitsam.results import RunResults, verify_results
from test_results import make_session, offset_method  # noqa: F401  (fixture)

OFFSET = "truth-offset"  # the test double registered by the offset_method fixture


@pytest.fixture(scope="module")
def analytic_session(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("cli") / "walk"
    make_session("walk", duration=3.0).save(folder)
    return folder


@pytest.fixture(scope="module")
def simulated_session(tmp_path_factory) -> Path:
    from gaitsam.sim.simulate import simulate_session

    folder = tmp_path_factory.mktemp("cli_sim") / "sim"
    simulate_session("paper2021", duration=2.0, seed=5, name="sim").save(folder)
    return folder


def test_latency_statistics_known_values():
    stats = latency_statistics([0.001] * 98 + [0.010, 0.100])
    assert stats["n"] == 100
    assert stats["median_ms"] == pytest.approx(1.0)
    assert stats["max_ms"] == pytest.approx(100.0)
    assert stats["p99_ms"] == pytest.approx(0.010 * 1e3 + 0.01 * (100.0 - 10.0), rel=1e-9)


def test_parse_overrides_types_each_value_by_its_field_and_refuses_junk(capsys):
    typed = parse_overrides(
        ["n_harmonics=4", "omega_from_imu=no", "r_theta=[1, 1, 10, 1, 1, 10]", "update_form=standard"], "ekf-fs"
    )
    assert typed == {
        "n_harmonics": 4,
        "omega_from_imu": False,
        "r_theta": [1.0, 1.0, 10.0, 1.0, 1.0, 10.0],
        "update_form": "standard",
    }
    assert type(typed["omega_from_imu"]) is bool
    assert main(["run", "x", "--method", "batch", "--set", "no-equals-sign"]) == 2
    assert "expected FIELD=VALUE" in capsys.readouterr().err
    for item, message in (
        ("n_harmonics=1_0", "expected a whole number"),
        ("n_harmonics=4.0", "expected a whole number"),
        ("omega_from_imu=maybe", "expected true or false"),
        ("n_harmonic=4", "did you mean n_harmonics"),
    ):
        assert main(["run", "x", "--method", "ekf-fs", "--set", item]) == 2
        err = capsys.readouterr().err
        assert message in err and item.split("=")[0] in err, err


@pytest.mark.usefixtures("offset_method")
def test_run_offline_writes_a_verified_folder(analytic_session, tmp_path, capsys):
    out = tmp_path / "res"
    code = main(["run", str(analytic_session), "--method", OFFSET, "--set", "offset_deg=1.5", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "mean angle RMSD 1.50°" in printed
    assert printed.strip().endswith(str(out))
    assert verify_results(out) is None
    # gaitsam report beside it, never inside (that would break the manifest).
    assert main(["report", str(out), "--no-svg"]) == 0
    assert (tmp_path / "res-report.html").is_file()
    assert verify_results(out) is None


def test_run_errors_are_clear(analytic_session, tmp_path, capsys):
    assert main(["run", str(tmp_path / "missing"), "--method", "ekf-ca", "--out", str(tmp_path / "o")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["run", str(analytic_session), "--method", "kalman", "--out", str(tmp_path / "o")]) == 2
    assert "unknown method 'kalman'" in capsys.readouterr().err
    assert main(["run", str(analytic_session), "--method", "ekf-ca", "--as-fast-as-possible"]) == 2
    assert "only applies with --follow" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("paced", [False, True])
def test_follow_prints_latency_and_writes_results(simulated_session, tmp_path, capsys, paced):
    if "ekf-ca" not in available_methods():
        pytest.skip("EKF-CA is not installed yet")
    out = tmp_path / "follow"
    argv = ["run", str(simulated_session), "--method", "ekf-ca", "--follow", "--out", str(out)]
    if not paced:
        argv.append("--as-fast-as-possible")
    code = main(argv)
    captured = capsys.readouterr()
    printed = captured.out
    # EKF-CA at the paper's V_opt can leave the anatomical ranges (issue 15): such a result is
    # written but flagged, and the exit status says so.
    assert code == (1 if RunResults.load(out).flagged else 0)
    assert ("FLAGGED" in captured.err) == bool(code)
    assert re.search(r"latency per estimate \(\d+\): median \d+\.\d\d ms, p95 \d+\.\d\d ms, p99 \d+\.\d\d ms", printed)
    assert re.search(r"t =\s+\d+\.\d\d s\s+hip flex R", printed)
    res = RunResults.load(out)
    online = res.diagnostics["online"]
    assert online["paced"] is paced
    assert online["estimates"] == len(res.trajectory) or online["estimates"] >= len(res.trajectory) // 2
    assert online["latency"]["p99_ms"] >= online["latency"]["median_ms"]
    if paced:
        # Paced to the timestamps: the run cannot finish before the session's own span has elapsed.
        span = res.trajectory.t[-1] - res.trajectory.t[0]
        assert online["wall_time_s"] >= span - 0.05
    assert res.provenance["options"]["online"] is True
    assert res.metrics is not None


@pytest.mark.usefixtures("offset_method")
def test_compare_cli_runs_a_study_and_resumes(analytic_session, tmp_path, capsys):
    study = tmp_path / "study.toml"
    study.write_text(
        f'sessions = ["{analytic_session}"]\n[study]\nname = "cli"\noutput = "out"\nmetrics = ["joints"]\n'
        f'[[methods]]\nname = "{OFFSET}"\nlabel = "off1"\noverrides = {{ offset_deg = 1.0 }}\n',
        encoding="utf-8",
    )
    assert main(["compare", str(study), "--workers", "1", "--threads", "--no-report"]) == 0
    printed = capsys.readouterr().out
    assert "1 run, 0 skipped, 0 failed" in printed
    assert "| Hip Flex./Ext. | deg | 1.00 | 1.00 |" in printed
    assert main(["compare", str(study), "--workers", "1", "--threads", "--no-report"]) == 0
    assert "0 run, 1 skipped, 0 failed" in capsys.readouterr().out
    assert main(["compare", str(study), "--workers", "1", "--threads", "--no-report", "--fresh"]) == 0
    assert "1 run, 0 skipped, 0 failed" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "out" / "results" / "walk" / "off1" / "COMPLETE").read_text())
    assert "coordinates.mot" in manifest["files"]


def test_follow_stopped_by_ctrl_c_keeps_what_was_estimated(simulated_session, tmp_path, monkeypatch, capsys):
    if "ekf-ca" not in available_methods():
        pytest.skip("EKF-CA is not installed yet")
    from gaitsam.session import SessionInput

    stream = SessionInput.measurement_stream

    def interrupted_stream(self):
        for item in stream(self):
            if item.t > 1.0:  # the operator presses Ctrl-C one second into the trial
                raise KeyboardInterrupt
            yield item

    monkeypatch.setattr(SessionInput, "measurement_stream", interrupted_stream)
    out = tmp_path / "stopped"
    argv = ["run", str(simulated_session), "--method", "ekf-ca", "--follow", "--as-fast-as-possible", "--out", str(out)]
    code = main(argv)
    assert "stopped by Ctrl-C" in capsys.readouterr().out
    res = RunResults.load(out)
    assert code == (1 if res.flagged else 0)  # see test_follow_prints_latency_and_writes_results
    assert res.diagnostics["online"]["interrupted"] is True
    assert res.trajectory.t[-1] <= 1.0 + 1e-9
    assert len(res.trajectory) > 10
