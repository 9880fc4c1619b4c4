"""``gaitsam compare``: a method-comparison study on Dask, resumable, with Tables I–III.

    gaitsam compare study.toml                         # LocalCluster, one worker per core
    gaitsam compare study.toml --scheduler tcp://head:8786   # an existing cluster (dask-jobqueue, SLURM)
    gaitsam compare study.toml --tables-only           # rewrite the tables from the results so far

Pairs already complete with the same inputs are skipped, so running the same
command again after a stop resumes where it stopped.  A failing pair is recorded
(``results/<session>/<label>.error.json``) and the study goes on; the exit code is 1
when any pair failed or was flagged (its estimate failed the output checks: it is
written and in the tables, with a note, but not certified).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare",
        help="run a method-comparison study (sessions × methods) on Dask and write Tables I–III",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("study", type=Path, help="study TOML (sessions or [sweep], [[methods]], metrics)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: the study's [study] output)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="existing Dask scheduler")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: one per core)")
    p.add_argument("--threads", action="store_true", help="LocalCluster with threads instead of processes")
    p.add_argument("--tables-only", action="store_true", help="only rewrite the tables from complete pairs")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="delete the results the study's ledger records and rerun every pair (the input key covers the "
        "sessions, methods, configs and overrides, not the gaitsam code: use this after changing an estimator's "
        "code); nothing the ledger does not name is deleted",
    )
    p.add_argument("--no-report", action="store_true", help="do not write the study's HTML report")
    p.add_argument("--quiet", "-q", action="store_true")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from gaitsam.progress import Progress
    from gaitsam.study import load_study, run_study
    from gaitsam.study.runner import plan_pairs, plan_sessions, study_output
    from gaitsam.study.tables import write_study_tables

    spec = load_study(args.study, output=args.out)

    def say(message: str) -> None:
        if not args.quiet:
            print(f"[{spec.name}] {message}", flush=True)

    # One writer per study output, and only into a folder that is a study output.
    with study_output(spec):
        if args.tables_only:
            pairs = plan_pairs(spec, plan_sessions(spec))
            tables = write_study_tables(spec, pairs)
            failed = []
        else:
            say(f"output: {spec.output}")
            counter: dict = {}

            def pair_done(result, outcome) -> None:
                # Pairs to run = all pairs less those already complete; N/M and time left per finished pair.
                if "bar" not in counter:
                    total = len(outcome.pairs) - len(outcome.skipped)
                    counter["bar"] = Progress(f"[{spec.name}] pairs", total=total, interval_s=0.0)
                if not args.quiet:
                    counter["bar"].advance(detail=f"{result['status']} {result['pair']}")

            try:
                outcome = run_study(
                    spec,
                    scheduler=args.scheduler,
                    n_workers=args.workers,
                    processes=not args.threads,
                    progress=say,
                    fresh=args.fresh,
                    on_pair_done=pair_done,
                )
            except KeyboardInterrupt:
                print(
                    "gaitsam compare: stopped; complete pairs are kept. Run the same command again to resume.",
                    file=sys.stderr,
                )
                return 130
            tables = outcome.tables
            failed = outcome.failed + list(outcome.flagged)
            say(
                f"{len(outcome.done)} run, {len(outcome.skipped)} skipped, {len(outcome.failed)} failed "
                f"in {outcome.wall_time_s:.1f} s" + (f"; {len(outcome.flagged)} flagged" if outcome.flagged else "")
            )
            for key in outcome.failed:
                print(f"  failed: {key}: {outcome.errors[key]}", file=sys.stderr)
            for key, reasons in outcome.flagged.items():
                # Written and in the tables (its errors against the truth are real), but not certified.
                print(
                    f"  FLAGGED: {key}: {reasons[0]}" + (f" (+{len(reasons) - 1} more)" if len(reasons) > 1 else ""),
                    file=sys.stderr,
                )
        if not args.no_report:
            from gaitsam.report import study_report

            report = study_report(spec)
            say(f"report: {report}")
    if not args.quiet:
        md = spec.output / "tables" / "table_i.md"
        if md.is_file():
            print(md.read_text(encoding="utf-8"))
    for name, files in tables.items():
        say(f"{name}: " + ", ".join(str(f) for f in files))
    return 1 if failed else 0
