"""``gaitsam run``: estimate one session with one method and write its results folder.

Offline (the researcher reprocessing a trial)::

    gaitsam run data/sample/walk --method batch --out results/walk/batch

Online, as if live (the lab)::

    gaitsam run data/sample/walk --method isam2 --follow            # paced to the timestamps
    gaitsam run data/sample/walk --method ekf-ca --follow --as-fast-as-possible

``--follow`` feeds :meth:`Session.measurement_stream` one measurement at a time to
the estimator's online form (:func:`gaitsam.pipeline.follow`), prints the current
estimate about once per second of session time, and at the end the per-measurement
latency statistics (median, p95, p99, max) and the real-time factor; they are also
stored in ``diagnostics.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from gaitsam.cli import CliError
from gaitsam.estimators.base import Estimator


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="estimate one session with one method and write a results folder",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", type=Path, help="session folder (with session.toml)")
    from gaitsam.estimators.registry import ESTIMATORS

    p.add_argument("--method", "-m", required=True, help=f"estimator: one of {', '.join(ESTIMATORS)}")
    p.add_argument("--config", type=Path, default=None, help="estimator config TOML")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override one config field, parsed by its type (true/false, numbers, [lists]); SECTION.FIELD for "
        "nested sections; repeatable",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results folder (default results/<session>/<method>); an existing one is replaced only when it is a "
        "gaitsam results folder, or empty",
    )
    p.add_argument("--skip", type=float, default=None, help="seconds skipped before comparing with the truth")
    p.add_argument("--no-gait", action="store_true", help="skip gait events, strides and GDI")
    p.add_argument(
        "--no-calibration-bands",
        action="store_true",
        help="bands from the estimator alone: do not add the calibration's uncertainty to the covariance (it costs "
        "about as much CPU as a batch estimate, for a subject whose calibration recorded one)",
    )
    p.add_argument("--follow", action="store_true", help="process the session as if live (online estimator)")
    p.add_argument(
        "--as-fast-as-possible",
        action="store_true",
        help="with --follow: do not wait for the timestamps, feed measurements back to back",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="print only the results folder")
    p.set_defaults(func=main)


def parse_overrides(items: list[str], method: str | None = None) -> dict[str, Any]:
    """``--set`` items typed by ``method``'s config fields: ``["imu.enabled=no"]`` → ``{"imu.enabled": False}``.

    Without a method the values stay command-line text, typed later by the config.
    """
    from gaitsam.config import parse_assignments

    assignments = parse_assignments(items)
    if method is None:
        return assignments
    from gaitsam.estimators.registry import method_overrides

    return method_overrides(method, assignments)


def main(args: argparse.Namespace) -> int:
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.pipeline import run_session
    from gaitsam.results import DEFAULT_SKIP_S, RunOptions, RunResults, check_results_destination

    if args.as_fast_as_possible and not args.follow:
        raise CliError("--as-fast-as-possible only applies with --follow")
    overrides = parse_overrides(args.overrides, args.method)  # typed: recorded as the run used them
    session_folder = args.session
    options = RunOptions(
        skip_s=DEFAULT_SKIP_S if args.skip is None else args.skip,
        online=args.follow,
        gait=not args.no_gait,
        calibration_bands=not args.no_calibration_bands,
    )
    if args.out is None:
        args.out = Path("results") / session_folder.resolve().name / args.method
    # Before any work: an --out that is not a gaitsam results folder is never replaced.
    check_results_destination(args.out)
    if args.follow:
        estimator = make_estimator(args.method, args.config, overrides)
        if type(estimator).online is Estimator.online:
            raise CliError(f"{args.method} has no online form; use isam2, fixed-lag, batch, ekf-ca or ekf-fs")
    if not args.quiet:
        if args.follow:
            mode = "as fast as possible" if args.as_fast_as_possible else "paced to the timestamps"
            print(f"gaitsam run --follow: {args.method} on {session_folder}, {mode} (Ctrl-C stops)", flush=True)
        else:
            print(f"gaitsam run: {args.method} on {session_folder} ...", flush=True)
    start = time.perf_counter()
    out = run_session(
        session_folder,
        args.method,
        args.out,
        config=args.config,
        overrides=overrides,
        options=options,
        paced=not args.as_fast_as_possible,
        quiet=args.quiet,
    )
    if args.follow:
        online = RunResults.load(out).diagnostics["online"]
        for what, key in (("per measurement", "latency"), ("per estimate", "estimate_latency")):
            lat = online[key]
            if lat["n"]:
                print(
                    f"latency {what} ({lat['n']}): median {lat['median_ms']:.2f} ms, p95 {lat['p95_ms']:.2f} ms, "
                    f"p99 {lat['p99_ms']:.2f} ms, max {lat['max_ms']:.2f} ms"
                )
        print(
            f"real-time factor {online['real_time_factor']:.1f}×"
            + (f"; {online['late_measurements']} measurements arrived late" if online["paced"] else "")
        )
    if not args.quiet:
        _print_summary(out, time.perf_counter() - start)
    print(out)
    return _report_checks(out)


def _report_checks(out: Path) -> int:
    """Print the input warnings and the output flags of a results folder; 1 when it is flagged."""
    from gaitsam.results import FLAGGED_FILE, RunResults

    res = RunResults.load(out)
    for checks in ("input_checks", "output_checks"):
        for warning in (res.diagnostics.get(checks) or {}).get("warnings", []):
            print(f"gaitsam run: warning: {warning}", file=sys.stderr)
    if res.flagged:
        shown = 5
        for reason in res.flagged[:shown]:
            print(f"gaitsam run: FLAGGED: {reason}", file=sys.stderr)
        if len(res.flagged) > shown:
            print(f"gaitsam run: FLAGGED: ... and {len(res.flagged) - shown} more", file=sys.stderr)
        print(
            f"gaitsam run: {out} is written but not certified (see {out / FLAGGED_FILE}); check the inputs above",
            file=sys.stderr,
        )
        return 1
    return 0


def _print_summary(out: Path, wall: float) -> None:
    from gaitsam.results import RunResults

    res = RunResults.load(out)
    print(f"  {len(res.trajectory)} samples in {wall:.1f} s")
    if res.metrics is not None:
        e = res.metrics["joint_errors"]
        print(
            f"  against the truth: mean angle RMSD {e['mean_angle_rmsd_deg']:.2f}° (CC {e['mean_angle_cc']:.2f}), "
            f"pelvis translations {e['mean_translation_rmsd_cm']:.2f} cm"
        )
    if res.events is not None:
        n = {s: len(v) for s, v in res.events["strides"].items()}
        print(f"  strides detected: right {n.get('r', 0)}, left {n.get('l', 0)}")
