"""``gaitsam run``: estimate one session with one method and write its results folder.

Offline (the researcher reprocessing a trial)::

    gaitsam run data/sample/walk --method batch --out results/walk/batch

Online, as if live (the lab)::

    gaitsam run data/sample/walk --method isam2 --follow            # paced to the timestamps
    gaitsam run data/sample/walk --method ekf-ca --follow --as-fast-as-possible

``--follow`` feeds :meth:`Session.measurement_stream` one measurement at a time to
the estimator's online form, prints the current estimate about once per second of
session time, and at the end the per-measurement latency statistics (median, p95,
p99, max) and the real-time factor; they are also stored in ``diagnostics.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam.cli import CliError

SHOWN_COORDINATES: tuple[tuple[str, str], ...] = (
    ("hip_flexion_r", "hip flex R"),
    ("knee_angle_r", "knee flex R"),
    ("hip_flexion_l", "hip flex L"),
    ("knee_angle_l", "knee flex L"),
)
"""What ``--follow`` prints live, in clinical signs (knee flexion positive)."""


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
    p.add_argument("--follow", action="store_true", help="process the session as if live (online estimator)")
    p.add_argument(
        "--as-fast-as-possible",
        action="store_true",
        help="with --follow: do not wait for the timestamps, feed measurements back to back",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="print only the results folder")
    p.set_defaults(func=main)


def parse_overrides(items: list[str], method: str | None = None) -> dict[str, Any]:
    """``--set`` items typed by ``method``'s config fields: ``["use_imu=no"]`` → ``{"use_imu": False}``.

    Without a method the values stay command-line text, typed later by the config.
    """
    from gaitsam.config import parse_assignments

    assignments = parse_assignments(items)
    if method is None:
        return assignments
    from gaitsam.estimators.registry import method_overrides

    return method_overrides(method, assignments)


def latency_statistics(latencies_s: np.ndarray) -> dict:
    """Median, p95, p99 and max of per-measurement latencies, in milliseconds."""
    x = np.asarray(latencies_s, dtype=float) * 1e3
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "median_ms": float(np.median(x)),
        "p95_ms": float(np.percentile(x, 95)),
        "p99_ms": float(np.percentile(x, 99)),
        "max_ms": float(x.max()),
        "mean_ms": float(x.mean()),
    }


def follow(session: Any, estimator: Any, *, paced: bool, out=None, quiet: bool = False) -> tuple[Any, dict]:
    """Feed ``session`` to ``estimator.online`` one measurement at a time.

    Returns the finished trajectory and the run diagnostics (latencies, lateness).
    Ctrl-C stops the feed; what was estimated until then is finished and returned.
    """
    from gaitsam.conventions import COORDINATE_INDEX, coordinates_to_display, opensim_to_clinical

    out = out or sys.stdout
    online = estimator.online(session)
    latencies: list[float] = []
    estimate_latencies: list[float] = []
    lateness: list[float] = []
    n_estimates = 0
    t0_session = None
    wall0 = time.perf_counter()
    next_print = 0.0
    interrupted = False
    try:
        for item in session.measurement_stream():
            if t0_session is None:
                t0_session = item.t
                wall0 = time.perf_counter()
            if paced:
                due = wall0 + (item.t - t0_session)
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    lateness.append(-wait)
            start = time.perf_counter()
            estimate = online.push(item)
            latencies.append(time.perf_counter() - start)
            if estimate is not None:
                n_estimates += 1
                estimate_latencies.append(latencies[-1])
                if not quiet and item.t - t0_session >= next_print:
                    next_print += 1.0
                    shown = coordinates_to_display(opensim_to_clinical(np.asarray(estimate.q)))
                    parts = [f"{label} {shown[COORDINATE_INDEX[c]]:6.1f}°" for c, label in SHOWN_COORDINATES]
                    recent = latency_statistics(np.array(estimate_latencies[-200:]))
                    print(
                        f"t = {estimate.t:7.2f} s  " + "  ".join(parts) + f"  | p95 latency {recent['p95_ms']:.1f} ms",
                        file=out,
                        flush=True,
                    )
    except KeyboardInterrupt:
        # Ctrl-C ends the live session: keep and write what was estimated so far.
        interrupted = True
        print("stopped by Ctrl-C: finishing with the measurements received so far", file=out, flush=True)
    wall = time.perf_counter() - wall0
    trajectory = online.finish()
    span = float(trajectory.t[-1] - trajectory.t[0]) if len(trajectory) > 1 else 0.0
    diag = {
        "online": {
            "paced": paced,
            "interrupted": interrupted,
            "measurements": len(latencies),
            "estimates": n_estimates,
            "latency": latency_statistics(np.array(latencies)),
            "estimate_latency": latency_statistics(np.array(estimate_latencies)),
            "late_measurements": len(lateness),
            "max_lateness_ms": float(max(lateness) * 1e3) if lateness else 0.0,
            "wall_time_s": wall,
            "real_time_factor": span / wall if wall > 0 else None,
        }
    }
    return trajectory, diag


def main(args: argparse.Namespace) -> int:
    from gaitsam.checks import require_estimable
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.io.atomic import output_lock
    from gaitsam.results import (
        DEFAULT_SKIP_S,
        RunOptions,
        check_results_destination,
        estimation_failed,
        estimator_config_dict,
        run_session,
        write_results,
    )
    from gaitsam.session import Session

    if args.as_fast_as_possible and not args.follow:
        raise CliError("--as-fast-as-possible only applies with --follow")
    overrides = parse_overrides(args.overrides, args.method)  # typed: recorded as the run used them
    session_folder = args.session
    options = RunOptions(
        skip_s=DEFAULT_SKIP_S if args.skip is None else args.skip, online=args.follow, gait=not args.no_gait
    )
    if args.out is None:
        args.out = Path("results") / session_folder.resolve().name / args.method
    # Before any work: an --out that is not a gaitsam results folder is never replaced.
    check_results_destination(args.out)
    if not args.follow:
        if not args.quiet:
            print(f"gaitsam run: {args.method} on {session_folder} ...", flush=True)
        start = time.perf_counter()
        out = run_session(
            session_folder, args.method, args.out, config=args.config, overrides=overrides, options=options
        )
        if not args.quiet:
            _print_summary(out, time.perf_counter() - start)
        print(out)
        return _report_checks(out)

    with output_lock(args.out, what="results folder"):
        session = Session.load(session_folder)
        input_checks = require_estimable(session)
        estimator = make_estimator(args.method, args.config, overrides)
        try:
            estimator.online(session)
        except NotImplementedError as e:
            raise CliError(f"{args.method} has no online form ({e}); use isam2, fixed-lag, ekf-ca or ekf-fs") from None
        if not args.quiet:
            mode = "as fast as possible" if args.as_fast_as_possible else "paced to the timestamps"
            print(f"gaitsam run --follow: {args.method} on {session_folder}, {mode} (Ctrl-C stops)", flush=True)
        try:
            trajectory, diag = follow(session, estimator, paced=not args.as_fast_as_possible, quiet=args.quiet)
        except (RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError, IndexError, KeyError) as e:
            raise estimation_failed(session_folder, args.method, e) from e
        diag["input_checks"] = input_checks.as_dict()
        if not trajectory.method:
            trajectory.method = args.method
        out = write_results(
            args.out,
            trajectory,
            session,
            method=args.method,
            session_folder=session_folder,
            config=args.config,
            overrides=overrides,
            estimator_config=estimator_config_dict(estimator),
            options=options,
            diagnostics=diag,
        )
    online = diag["online"]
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
        _print_summary(out, diag["online"]["wall_time_s"])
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
        for reason in res.flagged:
            print(f"gaitsam run: FLAGGED: {reason}", file=sys.stderr)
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
