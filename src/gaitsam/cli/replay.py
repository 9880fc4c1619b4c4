"""``gaitsam replay``: publish a recorded or simulated session as LSL streams at real-time pace.

Examples::

    gaitsam simulate --duration 60 --video --out sessions/sim01
    gaitsam replay sessions/sim01 --lab-config lab.toml --loopback    # then, in another terminal:
    gaitsam live lab.toml

Each unit's IMU samples become an LSL stream, and each camera's video in
``SESSION/videos`` is played by a stream of frame triggers (the frame number, at the
frame's capture time), which the live chain's camera workers follow.  ``--lab-config``
writes the lab config with which ``gaitsam live`` reads the replay; ``--loopback`` keeps
every stream on this computer (an ``lsl_api.cfg`` beside the lab config, named in it).
"""

from __future__ import annotations

import argparse
import json
import secrets
import signal
import threading
from pathlib import Path

from gaitsam.cli import CliError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="publish a session as live LSL streams (IMU and camera frame triggers)",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", type=Path, help="session folder (with videos/ for the cameras)")
    p.add_argument("--videos", type=Path, default=None, help="folder of the camera videos (default SESSION/videos)")
    p.add_argument("--imu-only", action="store_true", help="publish the IMU streams only")
    p.add_argument("--prefix", default="gaitsam_replay", help="stream name prefix (default gaitsam_replay)")
    p.add_argument("--start", type=float, default=0.0, help="session time to start from (s)")
    p.add_argument("--duration", type=float, default=None, help="seconds to replay (default: all)")
    p.add_argument("--lab-config", type=Path, default=None, help="write the lab config that reads this replay")
    p.add_argument("--live-out", type=Path, default=None, help="with --lab-config: the live session folder it names")
    p.add_argument("--method", default="fixed-lag", help="with --lab-config: the method it names (default fixed-lag)")
    p.add_argument("--loopback", action="store_true", help="keep the streams on this computer (LSL on 127.0.0.1)")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the live chain to subscribe")
    p.add_argument("--log", type=Path, default=None, help="write the replay's summary (JSON, with lsl_t0) here")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from gaitsam.live import lsl
    from gaitsam.live.replay import ReplayError, ReplayPublisher, check_lab_config_path
    from gaitsam.session import SessionError

    if args.loopback and args.lab_config is None:
        raise CliError("--loopback needs --lab-config: the live chain must read the same lsl_api.cfg")
    # The session and the output paths are checked before anything is written (pylsl is not loaded yet).
    try:
        publisher = ReplayPublisher(
            args.session,
            videos=args.videos,
            cameras=not args.imu_only,
            prefix=args.prefix,
            start_s=args.start,
            duration_s=args.duration,
        )
        if args.lab_config is not None:
            check_lab_config_path(args.lab_config)
    except (ReplayError, SessionError) as e:
        raise CliError(str(e)) from None
    api_config = None
    if args.loopback:
        api_config = args.lab_config.with_name(args.lab_config.stem + ".lsl_api.cfg")
        try:
            lsl.write_loopback_config(api_config, f"gaitsam-replay-{secrets.token_hex(4)}")
        except lsl.LslError as e:
            raise CliError(str(e)) from None
        lsl.configure(api_config)
    if args.lab_config is not None:
        live_out = args.live_out or args.lab_config.with_name(f"{args.session.resolve().name}-live")
        publisher.write_lab_config(args.lab_config, session_out=live_out, api_config=api_config, method=args.method)
        print(f"lab config for `gaitsam live`: {args.lab_config}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        summary = publisher.run(wait_for_consumers_s=args.wait, stop=stop)
    except lsl.LslError as e:
        raise CliError(str(e)) from None
    counts = ", ".join(f"{name} {n}" for name, n in summary["published"].items())
    print(f"published: {counts}" + ("  (stopped early)" if summary["stopped"] else ""))
    if summary["late_pushes"]:
        print(
            f"  {summary['late_pushes']} pushes more than 2 ms behind schedule "
            f"(p95 {summary['lateness_ms']['p95']:.1f} ms, max {summary['lateness_ms']['max']:.1f} ms)"
        )
    if args.log is not None:
        from gaitsam.io.atomic import atomic_write_text

        atomic_write_text(args.log, json.dumps(summary, indent=1) + "\n")
    return 0
