"""``gaitsam live``: estimate joint angles while the subject walks, from LSL streams and cameras.

Examples::

    gaitsam live lab.toml                          # the streams, cameras and method of lab.toml
    gaitsam live lab.toml --out sessions/walk02    # another session folder
    gaitsam live lab.toml --method ekf-fs --duration 60 --no-view

The IMU streams are read over Lab Streaming Layer, the cameras through OpenCV; the
raw streams are appended to a session folder as they arrive (Ctrl-C, a crash or a
power cut leave a session that ``gaitsam run --method batch`` reprocesses); the 18
coordinates and their standard deviations are published as LSL streams
``gaitsam_coordinates`` (at once) and ``gaitsam_coordinates_smoothed`` (fixed-lag);
hip and knee angles are printed about once a second and shown in a browser view.
The lab config is documented in ``docs/live-lab.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gaitsam.cli import CliError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "live",
        help="estimate joint angles live from LSL IMU streams and cameras",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("lab", type=Path, help="lab config TOML (docs/live-lab.md)")
    p.add_argument("--out", type=Path, default=None, help="session folder to record (default: the lab config's)")
    p.add_argument("--method", "-m", default=None, help="override [method] name: fixed-lag, isam2, ekf-ca or ekf-fs")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds of streams")
    p.add_argument("--no-view", action="store_true", help="no browser view")
    p.add_argument("--view-port", type=int, default=None, help="port of the browser view (0: any free port)")
    p.add_argument("--results", type=Path, default=None, help="also write the live estimate as a results folder here")
    p.add_argument("--quiet", "-q", action="store_true", help="print only the start and the summary")
    p.add_argument(
        "--record-calls",
        type=Path,
        default=None,
        metavar="FILE",
        help="debugging: write every call made on the estimator to FILE (a new file), to replay offline",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from gaitsam.live.config import ONLINE_METHODS, LabConfigError, load_lab_config
    from gaitsam.live.lsl import LslError
    from gaitsam.live.runner import LiveError, LiveRun

    try:
        lab = load_lab_config(args.lab, session_folder=args.out)
    except LabConfigError as e:
        raise CliError(str(e)) from None
    if args.method is not None:
        if args.method not in ONLINE_METHODS:
            raise CliError(f"--method {args.method!r} has no online form; choose one of {list(ONLINE_METHODS)}")
        lab.method = args.method
    if args.no_view:
        lab.display.view = False
    if args.view_port is not None:
        lab.display.view_port = args.view_port
    if lab.session_folder.exists():
        raise CliError(
            f"{lab.session_folder} exists; give a new session folder with --out (a live run never overwrites)"
        )
    run = LiveRun(lab, duration_s=args.duration, quiet=args.quiet, record_calls=args.record_calls)
    try:
        summary = run.run()
    except (LiveError, LslError, LabConfigError) as e:
        raise CliError(str(e)) from None
    _print_summary(summary, lab.session_folder)
    if args.results is not None and run.trajectory_ is not None:
        out = _write_results(args.results, run, lab)
        print(f"live estimate written to {out}")
    return 0


def _print_summary(summary: dict, folder: Path) -> None:
    lat = summary["latency"]["capture_to_publish"]
    print(f"stopped: {summary['stopped'] or 'end of streams'}; {summary['session_time_s']:.1f} s of streams")
    print(
        f"  estimates published: {summary['estimates']['filtered']} filtered, {summary['estimates']['smoothed']} smoothed"
    )
    if lat["n"]:
        print(
            f"  latency capture → published: median {lat['median_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms, "
            f"p99 {lat['p99_ms']:.1f} ms, max {lat['max_ms']:.1f} ms"
        )
    for name, c in summary["sequencer"]["streams"].items():
        extra = [f"{k} {c[k]}" for k in ("late", "rejected", "missing", "skipped", "empty") if c.get(k)]
        print(
            f"  {name}: {c['received']} received, {c['released']} estimated"
            + (", " + ", ".join(extra) if extra else "")
        )
    for event, n in summary["sequencer"]["events"].items():
        print(f"  {event}: {n}")
    for key in ("frames_not_estimated", "estimator_restarts"):
        if summary.get(key):
            print(f"  {key.replace('_', ' ')}: {summary[key]}")
    for error in summary["errors"]:
        print(f"  error: {error}", file=sys.stderr)
    print(f"session recorded in {folder} (reprocess with `gaitsam run {folder} --method batch`)")
    print(json.dumps({"live_json": str(folder / "live.json")}))


def _write_results(out: Path, run, lab) -> Path:
    from gaitsam.pipeline import write
    from gaitsam.results import RunOptions
    from gaitsam.session import Session

    session = Session.load(lab.session_folder)
    trajectory = run.trajectory_
    if not trajectory.method:
        trajectory.method = lab.method
    return write(
        out,
        trajectory,
        session,
        method=lab.method,
        session_folder=lab.session_folder,
        config=lab.method_config,
        overrides=lab.method_overrides,
        options=RunOptions(online=True),
        diagnostics={"live": run.summary_},
    )
