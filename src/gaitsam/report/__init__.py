"""Figures (PNG and SVG) and self-contained HTML reports, drawn from results folders.

- :mod:`~gaitsam.report.figures`: the paper's Figs. 5–9, the clinical kinematics grid and
  marker visibility;
- :mod:`~gaitsam.report.html`: one offline HTML file per run or study.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def report_results(folders: dict[str, str | Path], session_folder: str | Path | None, out: str | Path) -> Path:
    """HTML report of one session's results folders (label → folder); returns the HTML path."""
    from gaitsam.report.html import run_report
    from gaitsam.results import RunResults
    from gaitsam.session import Session

    results = {label: RunResults.load(folder) for label, folder in folders.items()}
    session = Session.load(session_folder) if session_folder is not None else None
    return run_report(results, session, out)


def study_report(spec: Any, out: str | Path | None = None) -> Path:
    """HTML report of a study (Tables I–III and figures); returns the HTML path."""
    from gaitsam.report.html import study_html

    return study_html(spec, out)


__all__ = ["report_results", "study_report"]
