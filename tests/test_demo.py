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
    # Table II has one column per method (and the raw markers, the reference); every method has its
    # strides matched to the truth's and a GDI.
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table_ii_lines(out)]
    header = rows[0]
    by_name = {r[0]: r for r in rows[2:]}
    for m in expected:
        j = header.index(m)
        assert re.fullmatch(r"\d+ / \d+", by_name["strides matched R / L"][j]), by_name["strides matched R / L"]
        assert re.fullmatch(r"-?\d+\.\d\d ± \d+\.\d\d", by_name["GDI"][j]), by_name["GDI"]
        assert re.fullmatch(r"\d+\.\d\d", by_name["stride NRMSD R (%)"][j]), by_name["stride NRMSD R (%)"]
    assert "report:" in capsys.readouterr().out
    # A second demo reuses the complete results.
    assert main(["demo"]) == code
    assert f"{len(expected)} already complete, 0 to run" in capsys.readouterr().out


def table_ii_lines(out) -> list[str]:
    """The table rows of the demo's Table II (Markdown), header first."""
    text = (out / "tables" / "table_ii.md").read_text()
    return [line for line in text.splitlines() if line.startswith("|")]
