"""``gaitsam calibrate imu|unit|wand|subject|apply``: the calibration chain (paper Sec. II.B).

- ``gaitsam calibrate imu RECORDING.csv --unit heel_r --out imu_heel_r.toml``: IMU
  intrinsics (Tedaldi 2014) from a static multi-pose recording (columns
  ``t,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z``).
- ``gaitsam calibrate unit --unit heel_r --dynamic SESSION --static SESSION --out unit.toml``:
  IMU-to-marker rotation and clock offset from the unit waved in view, bracelet transforms
  from static poses.
- ``gaitsam calibrate wand PIVOT.csv --out wand.toml``: the wand's tip by pivot calibration.
- ``gaitsam calibrate subject --landmarks FILE --static SESSION --out subject.toml``:
  anatomical calibration into a Subject file (several postures, feet flat, functional hip
  joint centres: ``docs/calibration.md``).
- ``gaitsam calibrate apply TRIAL --subject S --units U... --imu I... --out OUT``: the trial
  with the calibration applied.

Each writes TOML with its quality figures; a refused input writes nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.anatomy import FOOT_LANDMARK_NAMES, HJC_METHODS, LANDMARK_NAMES
from gaitsam.calibration.chain import (
    StaticPosture,
    UnitCalibration,
    apply_calibration,
    apply_units,
    calibrate_subject,
    calibrate_unit,
    calibrate_wand,
    clock_offset,
)
from gaitsam.calibration.imu_intrinsics import ImuIntrinsicCalibration, ImuIntrinsics, load_imu_intrinsics
from gaitsam.calibration.landmarks import WAND_COLUMNS, Pointing, WandRows, pointings_from_wand, wand_rows
from gaitsam.cli import CliError
from gaitsam.config import read_toml
from gaitsam.conventions import (
    COORDINATE_NAMES,
    ROTATION_INDICES,
    UNIT_NAMES,
    pose_from_position_quat,
    pose_to_position_quat,
)
from gaitsam.io.atomic import add_overwrite_argument, atomic_write_text, check_new_file
from gaitsam.io.tables import read_csv
from gaitsam.session import Session
from gaitsam.subject import Subject

IMU_COLUMNS = ("t", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("calibrate", help="IMU, unit, wand and subject calibration (paper Sec. II.B)")
    sub = p.add_subparsers(dest="step", metavar="STEP", required=True)

    imu = sub.add_parser("imu", help="IMU intrinsics from a static multi-pose recording (Tedaldi 2014)")
    imu.add_argument("recording", type=Path, help="CSV with columns " + ",".join(IMU_COLUMNS))
    imu.add_argument("--unit", choices=UNIT_NAMES, help="the unit this IMU belongs to (for calibrate apply)")
    imu.add_argument("--out", type=Path, default=Path("imu_calibration.toml"))
    imu.add_argument("--initial-static", type=float, default=2.0, help="seconds of stillness at the start")
    add_overwrite_argument(imu)
    imu.set_defaults(func=run_imu)

    unit = sub.add_parser("unit", help="IMU-to-marker rotation, clock offset and bracelet transforms of one unit")
    unit.add_argument("--unit", required=True, choices=UNIT_NAMES)
    unit.add_argument("--dynamic", type=Path, required=True, help="session folder: the unit waved in view")
    unit.add_argument("--static", type=Path, required=True, help="session folder: static poses, all markers in view")
    unit.add_argument("--imu", type=Path, help="the unit's IMU intrinsics (calibrate imu), applied to --dynamic")
    unit.add_argument("--out", type=Path, default=None, help="TOML to write (default: unit_<name>.toml)")
    add_overwrite_argument(unit)
    unit.set_defaults(func=run_unit)

    wand = sub.add_parser("wand", help="the wand's tip from a pivot recording (tip held in a dimple, wand turned)")
    wand.add_argument("recording", type=Path, help="CSV of wand marker poses: " + ",".join(WAND_COLUMNS))
    wand.add_argument("--out", type=Path, default=Path("wand.toml"))
    add_overwrite_argument(wand)
    wand.set_defaults(func=run_wand)

    subject = sub.add_parser("subject", help="anatomical calibration: landmarks + static posture -> subject.toml")
    subject.add_argument(
        "--landmarks",
        type=Path,
        nargs="+",
        required=True,
        help="one file per --static: CSV name,x,y,z[,t] (m, R0; repeated names are averaged), TOML name = [x,y,z], "
        "or wand marker poses (" + ",".join(WAND_COLUMNS[:5]) + ",...) with --wand",
    )
    subject.add_argument("--static", type=Path, nargs="+", required=True, help="session folder(s) of static postures")
    subject.add_argument("--wand", type=Path, help="wand tip (calibrate wand), for landmark files of wand poses")
    subject.add_argument("--units", type=Path, nargs="*", default=[], help="unit calibrations (calibrate unit)")
    subject.add_argument("--hjc", choices=HJC_METHODS, default="bell", help="hip-joint-centre method")
    subject.add_argument(
        "--hip-motion", type=Path, nargs=2, metavar=("RIGHT", "LEFT"), help="hip movement sessions (--hjc functional)"
    )
    subject.add_argument("--feet-flat", action="store_true", help="both feet stood flat on the floor when static")
    subject.add_argument(
        "--uncertainty-samples",
        type=int,
        default=50,
        help="Monte Carlo samples for the calibration's standard deviations (0: none)",
    )
    subject.add_argument("--template", type=Path, help="subject TOML giving the units' internal geometry")
    subject.add_argument("--name", default=None, help="subject name (default: the static session's name)")
    subject.add_argument("--out", type=Path, default=Path("subject.toml"))
    add_overwrite_argument(subject)
    subject.set_defaults(func=run_subject)

    apply = sub.add_parser("apply", help="write a trial with the calibrated subject, clock offset and IMU intrinsics")
    apply.add_argument("session", type=Path, help="the trial's session folder")
    apply.add_argument("--subject", type=Path, help="calibrated subject (calibrate subject)")
    apply.add_argument("--units", type=Path, nargs="*", default=[], help="unit calibrations: their clock offset")
    apply.add_argument("--imu", type=Path, nargs="*", default=[], help="IMU intrinsics (calibrate imu --unit)")
    apply.add_argument("--out", type=Path, required=True, help="session folder to write (must not exist)")
    apply.set_defaults(func=run_apply)


def _refused(source: Path | str, e: Exception) -> CliError:
    return CliError(f"{source}: {e}")


def _load_session(path: Path) -> Session:
    return Session.load(path)


# ---------------------------------------------------------------------------- imu
def read_imu_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        table = read_csv(path)
    except FileNotFoundError:
        raise CliError(f"{path}: file not found") from None
    problems = list(table.problems)
    missing = [c for c in IMU_COLUMNS if c not in table.header]
    if missing:
        raise CliError(f"{path}: line 1: missing column(s) {missing}; the header must be {','.join(IMU_COLUMNS)}")
    cols = {c: table.float_column(c, required=True, problems=problems) for c in IMU_COLUMNS}
    if problems:
        raise CliError("\n".join(problems))
    t = cols["t"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise CliError(f"{path}: line {int(table.lines[bad[0] + 1])}: time does not increase; sort the rows by t")
    acc = np.column_stack([cols["acc_x"], cols["acc_y"], cols["acc_z"]])
    gyro = np.column_stack([cols["gyro_x"], cols["gyro_y"], cols["gyro_z"]])
    return t, acc, gyro


def run_imu(args: argparse.Namespace) -> int:
    check_new_file(args.out, overwrite=args.overwrite)
    t, acc, gyro = read_imu_csv(args.recording)
    try:
        cal = ImuIntrinsicCalibration(initial_static_s=args.initial_static).calibrate(t, acc, gyro)
    except CalibrationError as e:
        raise _refused(args.recording, e) from None
    cal.save(args.out, unit=args.unit)
    r = cal.report_
    print(
        f"{args.recording}: {r['static_intervals']} static poses ({r['distinct_orientations']} distinct); "
        f"|g| residual {r['gravity_norm_rms_before_mg']:.1f} mg -> {r['gravity_norm_rms_after_mg']:.2f} mg RMS; "
        f"gyro gravity-direction residual {r['gyro_gravity_direction_rms_deg']:.3f} deg RMS"
    )
    print(f"wrote {args.out}")
    return 0


# ---------------------------------------------------------------------------- unit
def _pose_table(T: np.ndarray) -> dict:
    p, q = pose_to_position_quat(T)
    return {"position": p.tolist(), "quaternion": q.tolist()}


def _pose_from_table(table: dict, where: str, path: Path) -> np.ndarray:
    try:
        p = np.asarray(table["position"], dtype=float)
        q = np.asarray(table["quaternion"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise CliError(f"{path}: {where} needs position [x, y, z] and quaternion [w, x, y, z]") from None
    if p.shape != (3,) or q.shape != (4,) or not 0.9 < np.linalg.norm(q) < 1.1:
        raise CliError(f"{path}: {where} needs position [x, y, z] and a unit quaternion [w, x, y, z]")
    return pose_from_position_quat(p, q / np.linalg.norm(q))


def run_unit(args: argparse.Namespace) -> int:
    out = check_new_file(args.out or Path(f"unit_{args.unit}.toml"), overwrite=args.overwrite)
    dynamic = _load_session(args.dynamic)
    static = _load_session(args.static)
    intrinsics = load_imu_intrinsics(args.imu) if args.imu else None
    try:
        cal = calibrate_unit(args.unit, dynamic, static, intrinsics=intrinsics)
    except CalibrationError as e:
        raise CliError(f"{args.dynamic} / {args.static}: {e}") from None
    save_unit_calibration(out, cal)
    angle = np.rad2deg(Rotation.from_matrix(cal.unit_T_imu[:3, :3]).magnitude())
    a, b = cal.quality["alignment"], cal.quality["bracelet"]
    print(
        f"{args.unit}: IMU-to-marker rotation {angle:.2f} deg, clock offset {1000 * cal.imu_to_camera_offset:.2f} ms, "
        f"angular-velocity residual {a['angular_velocity_residual_rms_rad_s']:.3f} rad/s; bracelet from "
        f"{b['left']['used_poses']} still frames"
    )
    print(f"wrote {out}")
    return 0


def save_unit_calibration(path: Path, cal: UnitCalibration) -> Path:
    doc = {
        "unit": cal.unit,
        "unit_T_imu": _pose_table(cal.unit_T_imu),
        "unit_T_left": _pose_table(cal.unit_T_left),
        "unit_T_right": _pose_table(cal.unit_T_right),
        "imu_to_camera_offset_s": cal.imu_to_camera_offset,
        "quality": cal.quality,
    }
    return atomic_write_text(path, tomli_w.dumps(_plain(doc)))


def load_unit_calibration(path: Path) -> UnitCalibration:
    doc = read_toml(path, what="unit calibration")
    if doc.get("unit") not in UNIT_NAMES:
        raise CliError(f"{path}: unit = {doc.get('unit')!r} must be one of {UNIT_NAMES}; write it with calibrate unit")
    if "imu_to_camera_offset_s" not in doc:
        raise CliError(f"{path}: missing imu_to_camera_offset_s; write it with calibrate unit")
    return UnitCalibration(
        unit=doc["unit"],
        unit_T_imu=_pose_from_table(doc.get("unit_T_imu", {}), "unit_T_imu", path),
        unit_T_left=_pose_from_table(doc.get("unit_T_left", {}), "unit_T_left", path),
        unit_T_right=_pose_from_table(doc.get("unit_T_right", {}), "unit_T_right", path),
        imu_to_camera_offset=float(doc["imu_to_camera_offset_s"]),
        quality=doc.get("quality", {}),
    )


# ---------------------------------------------------------------------------- wand
def read_wand_csv(path: Path) -> WandRows:
    try:
        table = read_csv(path)
    except FileNotFoundError:
        raise CliError(f"{path}: file not found") from None
    problems = list(table.problems)
    missing = [c for c in WAND_COLUMNS if c not in table.header]
    if missing:
        raise CliError(f"{path}: line 1: missing column(s) {missing}; the header must be {','.join(WAND_COLUMNS)}")
    cols: dict[str, np.ndarray] = {c: table.text_column(c) for c in ("name", "camera")}
    for c in WAND_COLUMNS:
        if c not in cols:
            cols[c] = table.float_column(c, required=not c.startswith("alt_"), problems=problems)
    if problems:
        raise CliError("\n".join(problems))
    return wand_rows(cols)


def run_wand(args: argparse.Namespace) -> int:
    check_new_file(args.out, overwrite=args.overwrite)
    rows = read_wand_csv(args.recording)
    try:
        pivot = calibrate_wand(rows)
    except CalibrationError as e:
        raise _refused(args.recording, e) from None
    doc = {
        "tip": pivot.tip_.tolist(),
        "quality": {
            "frames": len(rows),
            "frames_with_other_pose": int(pivot.used_alt_.sum()),
            "residual_rms_mm": 1000 * pivot.rms_,
            "pivot": pivot.pivot_.tolist(),
        },
    }
    atomic_write_text(args.out, tomli_w.dumps(doc))
    print(
        f"{args.recording}: tip {np.round(1000 * pivot.tip_, 1).tolist()} mm in the marker frame, residual "
        f"{1000 * pivot.rms_:.2f} mm RMS over {len(rows)} frames"
    )
    print(f"wrote {args.out}")
    return 0


def load_wand_tip(path: Path) -> np.ndarray:
    doc = read_toml(path, what="wand calibration")
    tip = np.asarray(doc.get("tip", []), dtype=float)
    if tip.shape != (3,):
        raise CliError(f"{path}: tip must be [x, y, z] (m); write it with calibrate wand")
    return tip


# ---------------------------------------------------------------------------- subject
def read_landmarks(path: Path, *, tip: np.ndarray | None = None) -> list[Pointing]:
    """Pointings from a landmark file: positions (CSV or TOML) or wand marker poses (with ``tip``)."""
    if not path.exists():
        raise CliError(f"{path}: landmark file not found")
    if path.suffix.lower() == ".toml":
        doc = read_toml(path, what="landmark file")
        table = doc.get("landmarks", doc)
        if not isinstance(table, dict):
            raise CliError(f"{path}: landmarks must be a table NAME = [x, y, z] (metres, R0)")
        out = []
        for name, value in table.items():
            if isinstance(value, list):
                try:
                    out.append(Pointing(name, 0, np.nan, np.asarray(value, dtype=float).reshape(3), 1, 0.0))
                except (TypeError, ValueError):
                    raise CliError(f"{path}: landmark {name} = {value!r}; give [x, y, z] in metres") from None
        return out
    table = read_csv(path)
    if "px" in table.header and "name" in table.header:
        if tip is None:
            raise CliError(f"{path}: holds wand marker poses; give the wand's tip with --wand wand.toml")
        try:
            return pointings_from_wand(read_wand_csv(path), tip, source=str(path))
        except CalibrationError as e:
            raise CliError(str(e)) from None
    problems = list(table.problems)
    missing = [c for c in ("name", "x", "y", "z") if c not in table.header]
    if missing:
        raise CliError(f"{path}: line 1: missing column(s) {missing}; the header must be name,x,y,z (metres, R0)")
    xyz = np.column_stack([table.float_column(c, required=True, problems=problems) for c in ("x", "y", "z")])
    t = table.float_column("t", required=True, problems=problems) if "t" in table.header else np.full(len(xyz), np.nan)
    if problems:
        raise CliError("\n".join(problems))
    names = table.text_column("name")
    unknown = sorted(set(names.tolist()) - set(LANDMARK_NAMES) - set(FOOT_LANDMARK_NAMES))
    if unknown:
        raise CliError(
            f"{path}: unknown landmark name(s) {unknown}; expected {list(LANDMARK_NAMES)} and optionally "
            f"{list(FOOT_LANDMARK_NAMES)}"
        )
    count: dict[str, int] = {}
    out = []
    for i, n in enumerate(names):
        out.append(Pointing(str(n), count.get(str(n), 0), float(t[i]), xyz[i], 1, 0.0))
        count[str(n)] = count.get(str(n), 0) + 1
    return out


def run_subject(args: argparse.Namespace) -> int:
    check_new_file(args.out, overwrite=args.overwrite)
    if len(args.landmarks) != len(args.static):
        raise CliError(
            f"{len(args.static)} --static posture(s) but {len(args.landmarks)} --landmarks file(s): give one "
            "landmark file per static posture, in the same order"
        )
    if (args.hjc == "functional") != (args.hip_motion is not None):
        raise CliError("--hjc functional needs --hip-motion RIGHT LEFT (the hip movement sessions), and only it does")
    tip = load_wand_tip(args.wand) if args.wand else None
    statics = [_load_session(p) for p in args.static]
    template = Subject.load(args.template) if args.template else statics[0].subject
    template = apply_units(template, [load_unit_calibration(p) for p in args.units])
    postures = [
        StaticPosture(session=s, pointings=read_landmarks(lm, tip=tip), source=str(p))
        for s, p, lm in zip(statics, args.static, args.landmarks)
    ]
    hip = None
    if args.hip_motion:
        hip = {"r": _load_session(args.hip_motion[0]), "l": _load_session(args.hip_motion[1])}
    try:
        subject, report = calibrate_subject(
            postures,
            template,
            hjc_method=args.hjc,
            feet_flat=args.feet_flat,
            hip_sessions=hip,
            uncertainty_samples=max(0, args.uncertainty_samples),
        )
    except CalibrationError as e:
        raise CliError(f"{args.landmarks[0]}: {e}") from None
    subject.name = args.name or statics[0].name or subject.name
    doc = subject.to_dict()
    angles = {
        COORDINATE_NAMES[i]: float(np.mean([q[i] for q in report["static_joint_angles_deg"]])) for i in ROTATION_INDICES
    }
    doc["calibration"] = _plain(
        {
            "method": "anatomical calibration from wand landmarks (paper Sec. II.B.2)",
            "units": [str(p) for p in args.units],
            "static_joint_angles_deg": angles,
            **{k: v for k, v in report.items() if k != "static_joint_angles_deg"},
        }
    )
    atomic_write_text(args.out, tomli_w.dumps(doc))
    r = report["postures"][0]
    print(
        f"{subject.name}: {len(postures)} static posture(s), pelvis width {100 * r['pelvis_width_m']:.1f} cm, femur "
        f"{100 * subject.femur_length_r:.1f}/{100 * subject.femur_length_l:.1f} cm, tibia "
        f"{100 * subject.tibia_length_r:.1f}/{100 * subject.tibia_length_l:.1f} cm (R/L), HJC by {args.hjc}"
        + (", feet flat" if args.feet_flat else "")
    )
    print(f"wrote {args.out}")
    return 0


# ---------------------------------------------------------------------------- apply
def run_apply(args: argparse.Namespace) -> int:
    if args.out.exists():
        raise CliError(f"{args.out}: already exists; give a new folder for the calibrated trial")
    session = _load_session(args.session)
    subject = Subject.load(args.subject) if args.subject else None
    units = [load_unit_calibration(p) for p in args.units]
    intrinsics: dict[str, ImuIntrinsics] = {}
    for p in args.imu:
        cal = load_imu_intrinsics(p)
        if cal.unit is None:
            raise CliError(f"{p}: names no unit; write it with gaitsam calibrate imu --unit NAME")
        intrinsics[cal.unit] = cal
    try:
        offset = clock_offset(units)[0] if units else None
        out = apply_calibration(session, subject=subject, imu_to_camera_offset=offset, intrinsics=intrinsics)
    except CalibrationError as e:
        raise CliError(f"{args.session}: {e}") from None
    out.save(args.out, overwrite=False)
    print(
        f"wrote {args.out}: "
        + ", ".join(
            x
            for x in (
                "subject " + str(args.subject) if subject else "",
                f"clock offset {1000 * offset:.2f} ms" if offset is not None else "",
                f"IMU intrinsics of {sorted(intrinsics)}" if intrinsics else "",
            )
            if x
        )
    )
    return 0


def _plain(x):
    """numpy values as plain TOML values; None dropped."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items() if v is not None}
    if isinstance(x, np.generic | np.ndarray):
        return x.tolist()
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x if v is not None]
    return x
