"""``gaitsam gait``, ``gaitsam gdi-basis`` and ``gaitsam gdi``: clinical gait outputs.

- ``gaitsam gait TRAJECTORY|C3D|MOT --out DIR`` detects gait events (Zeni 2008),
  measures strides and spatio-temporal parameters, and scores the GDI and GPS.
- ``gaitsam gdi-basis CONTROLS --out FILE`` builds a GDI feature basis from a table
  of control strides.
- ``gaitsam gdi STRIDES [--basis FILE] --out FILE.csv`` scores strides from any lab.

Stride tables have the layout of ``data/gdi/fukuchi2018_controls_gdi9_strides.csv``:
one row per variable per stride with SessionID, Side, VariableName, Dim, StrideID
and GCpc_0 … GCpc_100 (degrees).
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import numpy as np

from gaitsam.cli import CliError
from gaitsam.io.atomic import add_overwrite_argument, check_new_file, check_replaceable, only_files


def register(subparsers: argparse._SubParsersAction) -> None:
    gait = subparsers.add_parser(
        "gait",
        help="gait events, strides, spatio-temporal parameters, GDI and GPS of a trial",
        description="Gait events (Zeni 2008), strides, spatio-temporal parameters, GDI and GPS of one trial.",
    )
    gait.add_argument("input", help="trajectory (.npz from `gaitsam run`), OpenSim .mot, or .c3d marker file")
    gait.add_argument("--out", required=True, help="output folder (written atomically)")
    add_overwrite_argument(gait, "the output folder of an earlier `gaitsam gait`")
    gait.add_argument("--belt-speed", type=float, default=None, help="treadmill belt speed (m/s); estimated if absent")
    gait.add_argument("--subject", default=None, help="subject TOML for the model's forward kinematics")
    gait.add_argument("--basis", default=None, help="GDI basis JSON (default: shipped Fukuchi 2018 controls)")
    gait.add_argument(
        "--speed-class",
        default="Free",
        choices=("VerySlow", "Slow", "Free", "Fast", "VeryFast"),
        help="Schwartz 2008 normative speed class for the GPS (default Free)",
    )
    gait.add_argument("--min-stride-time", type=float, default=0.6, help="shortest accepted stride (s)")
    gait.add_argument("--max-stride-time", type=float, default=2.5, help="longest accepted stride (s)")
    gait.set_defaults(func=run_gait)

    basis = subparsers.add_parser(
        "gdi-basis",
        help="build a GDI feature basis from control strides",
        description="Build a Gait Deviation Index basis (Schwartz & Rozumalski 2008) from control strides.",
    )
    basis.add_argument("controls", help="stride table of control strides (CSV)")
    basis.add_argument("--out", required=True, help="basis JSON to write")
    add_overwrite_argument(basis)
    basis.add_argument("--features", type=int, default=15, help="number of gait features (default 15)")
    basis.add_argument("--source", default=None, help="provenance text stored in the basis")
    basis.set_defaults(func=run_gdi_basis)

    gdi = subparsers.add_parser(
        "gdi",
        help="score strides with the Gait Deviation Index",
        description="Gait Deviation Index of every stride of a stride table.",
    )
    gdi.add_argument("strides", help="stride table (CSV)")
    gdi.add_argument("--basis", default=None, help="GDI basis JSON (default: shipped Fukuchi 2018 controls)")
    gdi.add_argument(
        "--leave-one-subject-out",
        action="store_true",
        help="ignore --basis: score each SessionID against a basis built from the other sessions",
    )
    gdi.add_argument("--out", required=True, help="CSV to write: SessionID, Side, StrideID, GDI")
    add_overwrite_argument(gdi)
    gdi.set_defaults(func=run_gdi)


def run_gait(args: argparse.Namespace) -> int:
    from gaitsam.gait.analysis import ANALYSIS_FILES, analyse_coordinates, analyse_markers, write_analysis
    from gaitsam.gait.gdi import GdiBasis
    from gaitsam.gait.gps import load_schwartz2008
    from gaitsam.gait.markers import read_c3d_markers

    check_replaceable(args.out, replaceable=only_files(ANALYSIS_FILES), overwrite=args.overwrite)
    path = Path(args.input)
    if not path.exists():
        raise CliError(f"{path}: no such file")
    basis = GdiBasis.load(args.basis) if args.basis else None
    normative = load_schwartz2008(speed=args.speed_class)
    options = {"min_stride_time_s": args.min_stride_time, "max_stride_time_s": args.max_stride_time}
    suffix = path.suffix.lower()
    common = dict(session=path.stem, belt_speed=args.belt_speed, basis=basis, normative=normative)
    if suffix == ".c3d":
        result = analyse_markers(read_c3d_markers(path), detector_options=options, **common)
    elif suffix in (".mot", ".npz"):
        t, q = _read_coordinates(path)
        result = analyse_coordinates(t, q, model=_model(args.subject), detector_options=options, **common)
    else:
        raise CliError(f"{path}: unknown input type {suffix!r}; give a trajectory .npz, an OpenSim .mot or a .c3d")
    out = write_analysis(result, args.out)
    n = {s: len(v) for s, v in result.events.strides.items()}
    print(f"{path.name}: {n.get('r', 0)} right and {n.get('l', 0)} left strides -> {out}")
    if result.gdi:
        print(f"  GDI {np.mean(list(result.gdi.values())):.1f} (mean of {len(result.gdi)} strides)")
    for note in result.notes:
        print(f"  note: {note}")
    return 0


def _read_coordinates(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if path.suffix.lower() == ".mot":
        from gaitsam.io.opensim import read_coordinates

        t, q, missing = read_coordinates(path)
        if missing:
            raise CliError(f"{path}: coordinates {missing} are absent; gait analysis needs all 18")
        return t, q
    from gaitsam.trajectory import Trajectory

    traj = Trajectory.load(path)
    return traj.t, traj.q


def _model(subject_path: str | None):
    from gaitsam.model import LowerLimbModel
    from gaitsam.subject import Subject

    return LowerLimbModel(Subject.load(subject_path) if subject_path else None)


def run_gdi_basis(args: argparse.Namespace) -> int:
    from gaitsam.gait.gdi import build_gdi_basis
    from gaitsam.gait.stride_table import read_stride_table

    check_new_file(args.out, overwrite=args.overwrite)
    strides = read_stride_table(args.controls)
    source = args.source or f"{Path(args.controls).name}: {len(strides)} control strides"
    basis = build_gdi_basis(strides, n_features=args.features, source=source)
    basis.save(args.out)
    print(
        f"{args.out}: {basis.features.shape[0]} features from {basis.n_controls} strides, "
        f"{100 * basis.variance_explained:.1f} % of the variance"
    )
    return 0


def run_gdi(args: argparse.Namespace) -> int:
    from gaitsam.gait.gdi import GdiBasis, leave_one_subject_out_gdi
    from gaitsam.gait.stride_table import read_stride_table
    from gaitsam.io.atomic import atomic_write_text

    check_new_file(args.out, overwrite=args.overwrite)
    strides = read_stride_table(args.strides)
    if args.leave_one_subject_out:
        scores = leave_one_subject_out_gdi(strides)
    else:
        scores = GdiBasis.load(args.basis).score(strides)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["SessionID", "Side", "StrideID", "GDI"])
    for s, g in zip(strides, scores):
        writer.writerow([s.session, s.side.upper(), s.stride, f"{g:.3f}"])
    atomic_write_text(args.out, buf.getvalue())
    print(f"{args.out}: GDI of {len(strides)} strides, mean {scores.mean():.1f} (SD {scores.std(ddof=1):.1f})")
    return 0
