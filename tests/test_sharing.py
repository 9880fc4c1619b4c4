"""Sharing results: one report per session, GDI from the strides ``gaitsam run`` writes."""

from __future__ import annotations

import csv
import json

import pytest

from gaitsam.cli import main as cli
from gaitsam.estimators import registry
from gaitsam.pipeline import run_session
from test_results import TruthOffset, make_session


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Results of two different sessions (a, b) and of a second method on a."""
    root = tmp_path_factory.mktemp("sharing")
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(
            registry.ESTIMATORS,
            "truth-offset",
            registry.EstimatorEntry(TruthOffset.__module__, "TruthOffset", "OffsetConfig", None, "test double"),
        )
        for name in ("a", "b"):
            make_session(name, duration=6.0, phase=0.3 if name == "b" else 0.0).save(root / name)
            out[name] = run_session(
                root / name, "truth-offset", root / "results" / name / "A", overrides={"offset_deg": 0.0}
            )
        out["a2"] = run_session(root / "a", "truth-offset", root / "results" / "a" / "B", overrides={"offset_deg": 2.0})
    return out


def test_report_refuses_results_of_different_sessions(runs, tmp_path, capsys):
    code = cli(["report", str(runs["a"]), str(runs["b"]), "--out", str(tmp_path / "r.html"), "--no-svg"])
    err = capsys.readouterr().err
    assert code == 2
    assert "2 different sessions" in err and "session a:" in err and "session b:" in err
    assert not (tmp_path / "r.html").exists()


def test_results_of_one_session_with_two_methods_go_together(runs):
    """The same session (by its files' checksums) under two methods is one report's input."""
    from gaitsam.report.html import ReportError, check_one_session
    from gaitsam.results import RunResults

    check_one_session({"A": RunResults.load(runs["a"]), "B": RunResults.load(runs["a2"])})  # no error
    with pytest.raises(ReportError):
        check_one_session({"A": RunResults.load(runs["a"]), "b": RunResults.load(runs["b"])})


def test_gdi_scores_the_strides_csv_that_run_writes(runs, tmp_path):
    folder = runs["a"]
    out = tmp_path / "gdi.csv"
    assert cli(["gdi", str(folder / "strides.csv"), "--out", str(out)]) == 0
    with out.open() as f:
        rows = list(csv.DictReader(f))
    stored = json.loads((folder / "gdi.json").read_text())
    for side in ("r", "l"):
        mine = [float(r["GDI"]) for r in rows if r["Side"] == side.upper()]
        assert mine == pytest.approx(stored[side]["per_stride"], abs=1e-3)  # the same strides, the same scores


def test_gdi_on_a_lone_run_strides_file_says_which_file_to_pass(runs, tmp_path, capsys):
    lone = tmp_path / "strides.csv"
    lone.write_text((runs["a"] / "strides.csv").read_text())
    assert cli(["gdi", str(lone), "--out", str(tmp_path / "g.csv")]) == 2
    err = capsys.readouterr().err
    assert "kinematics.csv" in err and "gaitsam gait" in err
