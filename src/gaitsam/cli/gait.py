"""``gaitsam gait``, ``gaitsam gdi-basis`` and ``gaitsam gdi``: clinical gait outputs.

- ``gaitsam gait TRAJECTORY|C3D|TRC|MOT --out DIR`` detects gait events (Zeni 2008),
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
    gait.add_argument("input", help="trajectory (.npz from `gaitsam run`), OpenSim .mot, or a .c3d / .trc marker file")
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
    gdi.add_argument(
        "strides",
        help="stride table of joint angles (CSV, e.g. `gait`'s kinematics.csv), or the strides.csv of a `run` results folder",
    )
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
    if path.is_dir():
        hint = (
            f"; give its trajectory: gaitsam gait {path / 'trajectory.npz'}"
            if (path / "trajectory.npz").is_file()
            else ""
        )
        raise CliError(f"{path}: is a folder, not a trajectory .npz, an OpenSim .mot, a .c3d or a .trc{hint}")
    basis = GdiBasis.load(args.basis) if args.basis else None
    normative = load_schwartz2008(speed=args.speed_class)
    options = {"min_stride_time_s": args.min_stride_time, "max_stride_time_s": args.max_stride_time}
    suffix = path.suffix.lower()
    common = dict(session=path.stem, belt_speed=args.belt_speed, basis=basis, normative=normative)
    if suffix == ".c3d":
        result = analyse_markers(read_c3d_markers(path), detector_options=options, **common)
    elif suffix == ".trc":
        result = analyse_markers(read_trc_markers(path), detector_options=options, **common)
    elif suffix in (".mot", ".npz"):
        t, q = _read_coordinates(path)
        result = analyse_coordinates(t, q, model=_model(args.subject), detector_options=options, **common)
    else:
        raise CliError(
            f"{path}: unknown input type {suffix!r}; give a trajectory .npz, an OpenSim .mot, a .c3d or a .trc"
        )
    out = write_analysis(result, args.out)
    n = {s: len(v) for s, v in result.events.strides.items()}
    print(f"{path.name}: {n.get('r', 0)} right and {n.get('l', 0)} left strides -> {out}")
    if result.gdi:
        print(f"  GDI {np.mean(list(result.gdi.values())):.1f} (mean of {len(result.gdi)} strides)")
    for note in result.notes:
        print(f"  note: {note}")
    return 0


def read_trc_markers(path: Path):
    """A TRC file as the marker trial the gait analysis takes (no stored events; the lab's
    vertical found from the data, as for C3D)."""
    from gaitsam.gait.markers import MarkerTrial, vertical_axis
    from gaitsam.io.trc import read_trc

    data = read_trc(path)
    trial = MarkerTrial(t=data.time, markers=dict(data.markers), up_axis=1, events=[], source=str(path))
    trial.up_axis = vertical_axis(trial)
    return trial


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


RUN_STRIDES_COLUMNS = ("side", "index", "heel_strike_s", "next_heel_strike_s")
"""The first columns of the spatio-temporal ``strides.csv`` that ``gaitsam run`` writes."""


def _is_run_strides(path: Path) -> bool:
    try:
        with path.open(encoding="utf-8-sig") as f:
            header = f.readline().strip().split(",")
    except OSError:
        return False
    return tuple(header[: len(RUN_STRIDES_COLUMNS)]) == RUN_STRIDES_COLUMNS


def _run_strides_kinematics(path: Path) -> list:
    """The GDI variables of the strides of a ``gaitsam run`` results folder.

    Its ``strides.csv`` holds times and lengths only; the joint-angle curves come from
    the ``trajectory.npz`` and ``events.json`` beside it, with the session's subject for
    the foot progression angle.
    """
    from types import SimpleNamespace

    from gaitsam.gait.trial import stride_kinematics
    from gaitsam.model import LowerLimbModel
    from gaitsam.results import ResultsError, RunResults

    folder = path.resolve().parent
    if (folder / "kinematics.csv").is_file() and not (folder / "trajectory.npz").is_file():
        # The strides.csv of `gaitsam gait`: its joint angles are in kinematics.csv beside it.
        raise CliError(
            f"{path}: this is the spatio-temporal strides.csv of `gaitsam gait` (times and lengths, no joint "
            f"angles); its joint angles are beside it: gaitsam gdi {folder / 'kinematics.csv'}"
        )
    try:
        res = RunResults.load(folder)
    except (ResultsError, FileNotFoundError) as e:
        raise CliError(
            f"{path}: this is the spatio-temporal strides.csv of `gaitsam run` (times and lengths, no joint angles), "
            f"and its results folder cannot be read ({e}); pass a stride table of joint angles instead: "
            "`gaitsam gait RESULTS/trajectory.npz --out DIR` writes DIR/kinematics.csv"
        ) from None
    if res.events is None:
        raise CliError(f"{folder}: no events.json in this results folder, so its strides have no cycles to score")
    from gaitsam.cli.view import find_session

    session = find_session(res, None)
    subject = session.subject if session is not None else None
    if subject is None:
        print(f"gaitsam gdi: the session of {folder} was not found; the default subject gives the foot progression")
    model = LowerLimbModel(subject)
    q = res.trajectory.q
    points = {name: model.point_positions_batch(q, name) for name in ("sacrum", "heel_r", "heel_l")}
    toes = {side: model.point_positions_batch(q, f"toe_{side}") for side in ("r", "l")}
    events = SimpleNamespace(
        strides={s: [tuple(p) for p in v] for s, v in res.events["strides"].items()},
        overground=bool(res.events.get("overground", False)),
    )
    name = res.provenance.get("inputs", {}).get("session_name") or folder.parent.name
    strides = stride_kinematics(res.trajectory, events, points, toes, name)
    if not strides:
        raise CliError(f"{path}: the results folder has no accepted strides to score")
    return strides


def run_gdi(args: argparse.Namespace) -> int:
    from gaitsam.gait.gdi import GdiBasis, leave_one_subject_out_gdi
    from gaitsam.gait.stride_table import read_stride_table
    from gaitsam.io.atomic import atomic_write_text

    check_new_file(args.out, overwrite=args.overwrite)
    path = Path(args.strides)
    strides = _run_strides_kinematics(path) if _is_run_strides(path) else read_stride_table(path)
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
