"""``gaitsam report``: one self-contained HTML report from results folders or a study.

    gaitsam report results/walk/batch                       # one run
    gaitsam report results/walk/batch results/walk/ekf-ca   # methods side by side on one session
    gaitsam report study.toml                               # a study: Tables I–III and figures

The session is found from each results folder's provenance (``--session`` overrides);
without it the clinical grid, inputs-vs-tracked and marker visibility are left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="write a self-contained HTML report from results folders or a study TOML",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("inputs", type=Path, nargs="+", help="results folders (one session), or one study TOML")
    p.add_argument("--session", type=Path, default=None, help="the session folder (default: from the provenance)")
    p.add_argument("--out", type=Path, default=None, help="HTML file (default: report.html beside the inputs)")
    p.add_argument("--no-svg", action="store_true", help="write the figures as PNG only (faster)")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing report (the HTML file and its figures folder)"
    )
    p.set_defaults(func=main)


def check_report_destination(out: Path, *, overwrite: bool) -> Path:
    """Refuse an existing report (HTML file or figures folder) unless ``overwrite``; before any work."""
    from gaitsam.io.atomic import check_new_file, check_replaceable
    from gaitsam.report.html import figures_folder

    check_new_file(out, overwrite=overwrite)
    # With --overwrite the figures are rewritten by name; any other file in their folder stays.
    check_replaceable(figures_folder(Path(out)), overwrite=overwrite, replaceable=lambda folder: None)
    return Path(out)


def main(args: argparse.Namespace) -> int:
    from gaitsam.cli import CliError
    from gaitsam.report.html import run_report, study_html
    from gaitsam.results import RunResults

    if len(args.inputs) == 1 and args.inputs[0].suffix == ".toml":
        from gaitsam.study import load_study

        spec = load_study(args.inputs[0])
        out = args.out or spec.output / "report.html"
        if args.out is not None:  # the default lies in the study's own output, which gaitsam rewrites
            check_report_destination(out, overwrite=args.overwrite)
        print(study_html(spec, out))
        return 0
    # Never inside a results folder: an extra file would break its checksum manifest.
    first = args.inputs[0].resolve()
    default = first.parent / (f"{first.name}-report.html" if len(args.inputs) == 1 else "report.html")
    results = {}
    # The inputs first (reading them writes nothing): a mistyped folder is the error to report, not
    # the report an earlier run left at the default path.
    for folder in args.inputs:
        if not folder.is_dir():
            raise CliError(f"{folder}: not a results folder (give folders written by `gaitsam run`, or a study TOML)")
        res = RunResults.load(folder)
        label = folder.name if folder.name not in results else f"{folder.parent.name}/{folder.name}"
        results[label] = res
    out = check_report_destination(args.out or default, overwrite=args.overwrite)
    session_folder = args.session
    if session_folder is None:
        recorded = next(iter(results.values())).provenance.get("inputs", {}).get("session_folder")
        if recorded and (Path(recorded) / "session.toml").is_file():
            session_folder = Path(recorded)
    session = None
    if session_folder is not None:
        from gaitsam.session import Session

        session = Session.load(session_folder)
    else:
        print("gaitsam report: session folder not found; figures that need the inputs are left out")
    print(run_report(results, session, out, svg=not args.no_svg))
    return 0
