"""``gaitsam demo`` end to end, with the real estimators on a simulated session.

The default test runs EKF-CA (the fastest method) on a short simulated session (the sample is
swapped for it to stay fast); the slow one runs the demo exactly as a user does,
on the embedded sample with all four methods.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from gaitsam.cli import demo as demo_cli
from gaitsam.cli import main
from gaitsam.estimators.registry import available_methods


def mean_angle_rmsd(table_md: str) -> dict[str, str]:
    """Method → the 'Mean (angle)' RMSD cell of Table I (Markdown)."""
    lines = table_md.splitlines()
    header = next(line for line in lines if line.startswith("| DoF"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    row = next(line for line in lines if line.startswith("| Mean (angle)"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    return {c[: -len(" RMSD")]: v for c, v in zip(cols, cells) if c.endswith(" RMSD") and not c.startswith("p ")}


@pytest.fixture(scope="module")
def short_sample(tmp_path_factory) -> Path:
    from gaitsam.sim.simulate import simulate_session

    folder = tmp_path_factory.mktemp("sample") / "sample_short"
    simulate_session("paper2021", duration=4.0, seed=3, name="sample_short").save(folder)
    return folder


def test_demo_writes_results_tables_and_report(short_sample, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(demo_cli, "find_sample", lambda: short_sample)
    methods = [m for m in ("ekf-ca",) if m in available_methods()]
    if not methods:
        pytest.skip("EKF-CA is not installed yet")
    out = tmp_path / "demo"
    code = main(["demo", "--out", str(out), "--methods", *methods, "--workers", "1"])
    printed = capsys.readouterr().out
    # A method whose estimate leaves the anatomical ranges (EKF-CA at V_opt, issue 15) is written,
    # shown and flagged, and the demo's exit status says so.
    flagged = [m for m in methods if (out / "results" / "sample_short" / m / "FLAGGED").is_file()]
    assert code == (1 if flagged else 0)
    assert all(f"FLAGGED sample_short/{m}" in printed for m in flagged)
    assert f"report:  {out.resolve() / 'report.html'}" in printed
    cells = mean_angle_rmsd((out / "tables" / "table_i.md").read_text())
    assert set(cells) == set(methods)
    assert all(re.fullmatch(r"\d+\.\d\d", v) for v in cells.values()), cells
    html = (out / "report.html").read_text()
    assert f"{methods[0]}: clinical kinematics" in html and "data:image/png;base64," in html
    for m in methods:
        assert (out / "results" / "sample_short" / m / "COMPLETE").is_file()


@pytest.mark.slow
def test_demo_as_the_user_runs_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code = main(["demo"])
    out = tmp_path / "gaitsam-demo"
    flagged = list((out / "results").glob("*/*/FLAGGED"))
    assert code == (1 if flagged else 0)
    cells = mean_angle_rmsd((out / "tables" / "table_i.md").read_text())
    expected = [m for m in demo_cli.DEMO_METHODS if m in available_methods()]
    assert sorted(cells) == sorted(expected)
    assert all(re.fullmatch(r"\d+\.\d\d", v) for v in cells.values()), cells
    t2 = (out / "tables" / "table_ii.md").read_text()
    for m in expected:
        # Every method has a GDI per side; stride-length errors need strides matched to the truth's
        # (a method whose events are off shows "—" there, and its matched/true counts say why).
        row = next(line for line in t2.splitlines() if line.startswith(f"| {m} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(re.fullmatch(r"\d+\.\d\d", c) for c in cells[-2:]), row
        assert re.fullmatch(r"\d+/\d+ / \d+/\d+", cells[5]), row
    assert "report:" in capsys.readouterr().out
    # A second demo reuses the complete results.
    assert main(["demo"]) == code
    assert f"{len(expected)} already complete, 0 to run" in capsys.readouterr().out
