"""``gaitsam export``: a results folder to C3D, TRC and OpenSim.

    gaitsam export results/walk/batch --c3d walk.c3d --trc walk.trc
    gaitsam export results/walk/batch --osim subject.osim     # the subject's model (opensim extra)

C3D (through ezc3d) holds the virtual unit, landmark and segment markers, the joint
angles as Plug-in-Gait-style points and the gait events; TRC the same markers for
OpenSim.  Both store one sampling rate: the estimate is resampled onto a regular grid
at ``--rate`` (default: its median rate), by linear interpolation of the coordinates,
and the command says so.  Without ``--c3d``/``--trc``/``--osim`` it writes
``<results>.c3d`` and ``<results>.trc`` beside the folder.  Existing files are kept
unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def register(subparsers: argparse._SubParsersAction) -> None:
    from gaitsam.io.atomic import add_overwrite_argument

    p = subparsers.add_parser(
        "export",
        help="export a results folder as C3D / TRC markers and angles, or the subject's model as .osim",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("results", type=Path, help="a results folder written by `gaitsam run`")
    p.add_argument("--c3d", type=Path, default=None, help="C3D file to write")
    p.add_argument("--trc", type=Path, default=None, help="TRC file to write")
    p.add_argument("--osim", type=Path, default=None, help="OpenSim model (.osim) of the subject to write")
    p.add_argument("--session", type=Path, default=None, help="the session folder (default: from the provenance)")
    p.add_argument("--rate", type=float, default=None, help="sampling rate of the C3D/TRC (Hz; default: median)")
    p.add_argument("--units", default="mm", choices=("mm", "m"), help="length unit of the C3D/TRC (default mm)")
    add_overwrite_argument(p, "existing output files")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from gaitsam.cli import CliError
    from gaitsam.cli.view import find_session
    from gaitsam.io.atomic import check_new_file
    from gaitsam.io.export import regular_rate, resample, virtual_markers, write_c3d, write_trc_markers
    from gaitsam.results import RunResults

    if not args.results.is_dir():
        raise CliError(f"{args.results}: not a results folder (give a folder written by `gaitsam run`)")
    folder = args.results.resolve()
    if args.c3d is None and args.trc is None and args.osim is None:
        args.c3d, args.trc = folder.parent / f"{folder.name}.c3d", folder.parent / f"{folder.name}.trc"
    outputs = [p for p in (args.c3d, args.trc, args.osim) if p is not None]
    for path in outputs:  # refuse before any work
        check_new_file(path, overwrite=args.overwrite)
    results = RunResults.load(folder)
    session = find_session(results, args.session)
    if session is None:
        raise CliError(f"{folder}: its session folder was not found; pass --session (the subject gives the markers)")
    subject = session.subject

    if args.osim is not None:
        from gaitsam.io.opensim import write_osim

        print(write_osim(subject, args.osim))
    if args.c3d is None and args.trc is None:
        return 0
    trajectory = results.trajectory
    native = regular_rate(trajectory.t)
    rate = args.rate or native
    if rate is None:  # camera frames with jitter: the nearest whole rate
        rate = round(1.0 / float(np.median(np.diff(trajectory.t))))
    if rate <= 0:
        raise CliError(f"--rate must be positive, got {rate}")
    if native is None or args.rate is not None:
        trajectory = resample(trajectory, rate)
        print(f"gaitsam export: resampled the estimate to {rate:g} Hz (linear interpolation of the coordinates)")
    data = virtual_markers(trajectory, subject, results.events)
    if args.c3d is not None:
        print(write_c3d(args.c3d, data, units=args.units))
    if args.trc is not None:
        print(write_trc_markers(args.trc, data, units=args.units))
    return 0
