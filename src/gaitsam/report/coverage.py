"""The measured coverage of each method's uncertainty bands, beside the bands it draws.

The kinematics grid shades ``±2σ`` from the estimator's covariance; with a truth, the
results folder's ``metrics.json`` holds how often the truth actually fell inside the
nominal 95 % band (``band_coverage``, :func:`gaitsam.gait.coverage.band_coverage`).  This
table puts the two side by side: a band that holds the truth far less than 95 % of the time
is overconfident and says so.  A column says whether the band holds the calibration's uncertainty
(:mod:`gaitsam.calibration.uncertainty`: only when the subject file records it).
"""

from __future__ import annotations

from html import escape
from typing import Any

from gaitsam.gait.coverage import DOF_GROUPS

TOLERANCE = (0.90, 0.98)
"""Coverage of a nominal 95 % band read as honest."""


def coverage_rows(results: dict[str, Any]) -> list[tuple[str, dict[str, float], float]]:
    """``(method, coverage per DoF group, nominal)`` for every method whose metrics hold one."""
    rows = []
    for label, res in results.items():
        cov = (res.metrics or {}).get("band_coverage")
        if cov:
            rows.append((label, cov["groups"], float(cov.get("nominal", 0.95))))
    return rows


def calibration_in_band(res: Any) -> str:
    """Whether a run's bands hold the calibration's uncertainty, from its diagnostics."""
    stage = (getattr(res, "diagnostics", None) or {}).get("calibration_uncertainty")
    if not isinstance(stage, dict):
        return "not recorded"
    return "yes" if stage.get("applied") else f"no: {stage.get('reason', 'not applied')}"


def coverage_table(results: dict[str, Any]) -> str:
    """HTML table of the measured coverage per method and DoF group ("" without any)."""
    rows = coverage_rows(results)
    if not rows:
        return ""
    lo, hi = TOLERANCE
    head = "<th>method</th><th>nominal</th>" + "".join(f"<th>{escape(g)}</th>" for g in DOF_GROUPS)
    head += "<th>calibration's uncertainty in the band</th>"
    body = []
    for label, groups, nominal in rows:
        cells = []
        for g in DOF_GROUPS:
            c = groups.get(g)
            if c is None or c != c:  # no band for this group (null in JSON, NaN in memory)
                cells.append("<td>—</td>")
                continue
            verdict = "" if lo <= c <= hi else (" (overconfident)" if c < lo else " (too wide)")
            cells.append(f"<td>{100 * c:.0f} %{verdict}</td>")
        cells.append(f"<td>{escape(calibration_in_band(results[label]))}</td>")
        body.append(f"<tr><td>{escape(label)}</td><td>{100 * nominal:.0f} %</td>{''.join(cells)}</tr>")
    return (
        "<table><caption>Measured coverage of the estimators' nominal 95 % bands (share of the truth inside "
        "q ± 1.96σ, per group of coordinates; the shaded ±2σ bands above are these bands)</caption>"
        f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
    )
