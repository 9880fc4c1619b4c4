"""``gaitsam simulate``: write a simulated treadmill session with its truth.

Examples::

    gaitsam simulate --preset paper2021 --duration 60 --seed 1 --out sessions/sim01
    gaitsam simulate --preset my_lab.toml --motion my_walk_ik.mot --out sessions/mine
    gaitsam simulate --print-preset hard > my_lab.toml     # a preset to copy and edit
    gaitsam simulate --markers walk.c3d --out sessions/real01   # real motion, the preset's sensors
    gaitsam simulate --preset ideal --duration 5 --video --out sessions/vid   # + synthetic videos
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

from gaitsam.cli import CliError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate a VIMU treadmill session with known truth",
        description=(
            "Simulate treadmill walking driven by real gait data and write a gaitsam session folder: "
            "IMU streams, marker observations, the calibrated subject, and truth/ (true coordinates, "
            "true subject and sensor truth).  Deterministic for a seed."
        ),
    )
    p.add_argument("--preset", default="paper2021", help="ideal, paper2021, hard, or a preset TOML (default paper2021)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of walking (default 60)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--out", type=Path, help="session folder to write")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing session folder at --out (only one holding nothing but a session's files)",
    )
    p.add_argument(
        "--motion",
        help="drive the simulation with this motion: an OpenSim .mot in the 18 gaitsam coordinates, "
        "a cycle-averaged angle table (Fukuchi layout), or gait2392 / fukuchi",
    )
    p.add_argument("--stride-time", type=float, help="mean stride time (s); default: the motion's own")
    p.add_argument("--name", help="session name (default sim_<preset>_seed<seed>)")
    p.add_argument(
        "--video",
        action="store_true",
        help="also render one video per camera into OUT/videos (ArUco textures on a plain background, "
        "about 0.1 s per frame: 2 minutes per camera for 60 s)",
    )
    p.add_argument(
        "--calibration",
        type=Path,
        metavar="DIR",
        help="also write the subject's calibration recordings into DIR (must not exist): IMU multi-pose, unit "
        "wave and static poses, wand pivot and pointings, static postures, hip movements (docs/calibration.md)",
    )
    p.add_argument("--print-preset", metavar="PRESET", help="print a preset's TOML (to copy and edit) and exit")
    real = p.add_argument_group(
        "real motion",
        "drive the units with a marker trial's own skin markers (the preset gives the sensors); the truth is "
        "multibody kinematics of the 18-DoF model on all the trial's markers (gaitsam.sim.from_markers)",
    )
    real.add_argument(
        "--markers", type=Path, metavar="TRIAL", help="a C3D or TRC marker trial (its length sets the duration)"
    )
    real.add_argument("--static", type=Path, help="a static standing trial of the same subject, to scale the model")
    real.add_argument("--marker-set", help="the trial's marker set (default: the one whose labels fit)")
    real.add_argument("--marker-sets", type=Path, metavar="FILE", help="a TOML of your lab's marker sets")
    real.add_argument("--belt-speed", type=float, help="treadmill trials: the belt speed (m/s); default estimated")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gaitsam.sim import PRESETS, load_preset
    from gaitsam.sim.config import preset_path
    from gaitsam.sim.simulate import Simulator

    if args.print_preset:
        if args.print_preset not in PRESETS:
            raise CliError(f"unknown preset {args.print_preset!r}; presets are {', '.join(PRESETS)}")
        print(preset_path(args.print_preset).read_text(encoding="utf-8"), end="")
        return 0
    if args.out is None:
        raise CliError("give --out DIR, the session folder to write")
    from gaitsam.io.atomic import check_replaceable
    from gaitsam.session import replaceable_session

    if args.markers is not None and (args.motion or args.stride_time is not None or args.video):
        raise CliError("--markers gives the motion: drop --motion, --stride-time and --video")
    if args.markers is not None and args.calibration is not None:
        raise CliError("--calibration records a simulated subject's calibration; drop it with --markers")
    check_replaceable(args.out, replaceable=replaceable_session, overwrite=args.overwrite)
    if args.calibration is not None and args.calibration.exists():
        raise CliError(f"{args.calibration}: exists; give a new folder for the calibration recordings")
    if args.markers is not None:
        return _run_markers(args)
    if not args.duration > 0:
        raise CliError(f"--duration {args.duration} must be > 0 seconds")
    config = load_preset(args.preset)
    motion = config.motion
    if args.motion:
        motion = dataclasses.replace(motion, source=args.motion)
    if args.stride_time is not None:
        if not args.stride_time > 0:
            raise CliError(f"--stride-time {args.stride_time} must be > 0 seconds")
        motion = dataclasses.replace(motion, stride_time=args.stride_time)
    config = dataclasses.replace(config, motion=motion)
    logging.basicConfig(level=logging.WARNING, format="gaitsam simulate: %(message)s")
    simulator = Simulator(config, seed=args.seed)
    session = simulator.simulate(args.duration, name=args.name)
    session.save(args.out, overwrite=args.overwrite)
    meta = session.metadata
    print(f"wrote {args.out}: {args.duration:g} s of {meta['preset']} walking, seed {args.seed}")
    print(
        f"  motion: {meta['motion_source']}, stride time {meta['stride_time']:.3f} s, belt {session.belt_speed:.3f} m/s"
    )
    if meta["motion_unmapped"]:
        print(f"  not mapped to the 18-DoF model: {', '.join(meta['motion_unmapped'])}")
    if meta["motion_filled"]:
        print(f"  absent from the motion (filled from Gait2392 or held at zero): {', '.join(meta['motion_filled'])}")
    print(
        f"  {len(session.markers)} marker observations from {len(session.cameras)} cameras; truth in {args.out / 'truth'}"
    )
    if args.calibration is not None:
        from gaitsam.sim.calibration_chain import record_calibration

        record_calibration(simulator, session, args.calibration)
        print(f"  calibration recordings in {args.calibration} (gaitsam calibrate: docs/calibration.md)")
    if args.video:
        from gaitsam.sim.video import write_session_videos

        sensors = session.truth.sensors
        n_frames = sum(sensors[f"camera__{name}__t_recorded"].size for name in session.cameras)
        print(f"  rendering {n_frames} video frames ...", flush=True)
        videos = write_session_videos(simulator, session, args.out)
        print(f"  videos in {videos} (one per camera, with timestamp sidecars and camera files)")
    return 0


def _run_markers(args: argparse.Namespace) -> int:
    """``--markers TRIAL``: a session driven by a real marker trial."""
    from gaitsam.mocap.kinematics import MarkerModelError
    from gaitsam.mocap.marker_sets import MarkerSetError
    from gaitsam.mocap.trial import MocapTrialError
    from gaitsam.sim import load_preset
    from gaitsam.sim.from_markers import MarkerDrivenError, MarkerDrivenSimulator

    config = load_preset(args.preset)
    logging.basicConfig(level=logging.WARNING, format="gaitsam simulate: %(message)s")
    try:
        session = MarkerDrivenSimulator(config, seed=args.seed).simulate(
            args.markers,
            static=args.static,
            marker_set=args.marker_set,
            marker_sets=args.marker_sets,
            belt_speed=args.belt_speed,
            name=args.name,
        )
    except (MocapTrialError, MarkerSetError, MarkerModelError, MarkerDrivenError) as e:
        raise CliError(str(e)) from None
    session.save(args.out, overwrite=args.overwrite)
    meta = session.metadata
    walking = "overground, in a frame travelling at" if meta["overground"] else "treadmill, belt"
    print(f"wrote {args.out}: {meta['duration']:.2f} s of real motion from {args.markers}, preset {meta['preset']}")
    print(f"  marker set {meta['marker_set']}; {walking} {session.belt_speed:.3f} m/s")
    for unit, points in meta["units_from"].items():
        print(f"  {unit} unit on {points}")
    for note in meta["trial_notes"][1:]:
        print(f"  {note}")
    print(
        f"  truth: multibody kinematics on {meta['reference_markers']} markers, residual RMS "
        f"{meta['reference_rms_mm']:.1f} mm (max {meta['reference_max_mm']:.1f} mm); scaled from the "
        f"{meta['scaling']['calibration']}"
    )
    print(
        f"  {len(session.markers)} marker observations from {len(session.cameras)} cameras; truth in {args.out / 'truth'}"
    )
    return 0
