"""``gaitsam calibrate imu|unit|subject``: the paper's calibration procedures (Sec. II.B).

- ``gaitsam calibrate imu RECORDING.csv --out imu.toml``: IMU intrinsics (Tedaldi 2014)
  from a static multi-pose recording (columns ``t,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z``).
- ``gaitsam calibrate unit --unit heel_r --dynamic SESSION --static SESSION --out unit.toml``:
  IMU-to-marker rotation and clock offset from a dynamic recording, bracelet transforms
  from a static one.
- ``gaitsam calibrate subject --landmarks FILE --static SESSION --out subject.toml``:
  anatomical calibration into a Subject file.

Each writes TOML with its quality figures; a refused input writes nothing.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.anatomy import HJC_METHODS, LANDMARK_NAMES, AnatomicalCalibration
from gaitsam.calibration.bracelet import BraceletCalibration
from gaitsam.calibration.imu_intrinsics import ImuIntrinsicCalibration
from gaitsam.calibration.unit_alignment import ImuMarkerAlignment
from gaitsam.cli import CliError
from gaitsam.conventions import UNIT_NAMES, pose_to_position_quat
from gaitsam.io.atomic import add_overwrite_argument, atomic_write_text, check_new_file
from gaitsam.io.tables import read_csv
from gaitsam.session import Session
from gaitsam.subject import Subject

IMU_COLUMNS = ("t", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("calibrate", help="IMU, unit and subject calibration (paper Sec. II.B)")
    sub = p.add_subparsers(dest="step", metavar="STEP", required=True)

    imu = sub.add_parser("imu", help="IMU intrinsics from a static multi-pose recording (Tedaldi 2014)")
    imu.add_argument("recording", type=Path, help="CSV with columns " + ",".join(IMU_COLUMNS))
    imu.add_argument("--out", type=Path, default=Path("imu_calibration.toml"))
    imu.add_argument("--initial-static", type=float, default=2.0, help="seconds of stillness at the start")
    add_overwrite_argument(imu)
    imu.set_defaults(func=run_imu)

    unit = sub.add_parser("unit", help="IMU-to-marker rotation, clock offset and bracelet transforms of one unit")
    unit.add_argument("--unit", required=True, choices=UNIT_NAMES)
    unit.add_argument("--dynamic", type=Path, required=True, help="session folder: the unit waved in view")
    unit.add_argument("--static", type=Path, required=True, help="session folder: static poses, all markers in view")
    unit.add_argument("--out", type=Path, default=None, help="TOML to write (default: unit_<name>.toml)")
    add_overwrite_argument(unit)
    unit.set_defaults(func=run_unit)

    subject = sub.add_parser("subject", help="anatomical calibration: landmarks + static posture -> subject.toml")
    subject.add_argument("--landmarks", type=Path, required=True, help="CSV name,x,y,z (m, R0) or TOML name = [x,y,z]")
    subject.add_argument("--static", type=Path, required=True, help="session folder of the static posture")
    subject.add_argument("--hjc", choices=HJC_METHODS, default="bell", help="hip-joint-centre regression")
    subject.add_argument("--template", type=Path, help="subject TOML giving the units' internal geometry")
    subject.add_argument("--name", default=None, help="subject name (default: the static session's name)")
    subject.add_argument("--out", type=Path, default=Path("subject.toml"))
    add_overwrite_argument(subject)
    subject.set_defaults(func=run_subject)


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
        raise CliError(f"{args.recording}: {e}") from None
    cal.save(args.out)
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


def _load_session(path: Path) -> Session:
    return Session.load(path)


def _frames_with_all_markers(session: Session, unit: str) -> dict[str, np.ndarray]:
    """World poses of the three markers in every (camera, frame) where all are seen."""
    obs = session.markers.for_unit(unit)
    poses = obs.poses()
    groups: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    for k in range(len(obs)):
        groups.setdefault((str(obs.camera[k]), int(obs.frame[k])), {})[str(obs.role[k])] = poses[k]
    complete = [g for g in groups.values() if {"central", "left", "right"} <= set(g)]
    if not complete:
        raise CliError(f"no frame shows all three markers of unit {unit}; record the static poses with all in view")
    return {role: np.array([g[role] for g in complete]) for role in ("central", "left", "right")}


def run_unit(args: argparse.Namespace) -> int:
    out = check_new_file(args.out or Path(f"unit_{args.unit}.toml"), overwrite=args.overwrite)
    dynamic = _load_session(args.dynamic)
    static = _load_session(args.static)
    unit = args.unit
    if unit not in dynamic.imu:
        raise CliError(f"{args.dynamic}: no IMU stream for unit {unit}")
    central = dynamic.markers.for_unit(unit)
    central = central.select(central.role == "central")
    if len(central) < 30:
        raise CliError(f"{args.dynamic}: only {len(central)} central-marker observations of {unit}; need 30+")
    # One camera's stream: angular velocity needs consecutive frames of one camera.
    camera = max(central.camera_names(), key=lambda c: int(np.sum(central.camera == c)))
    central = central.select(central.camera == camera)
    order = np.argsort(central.t)
    w_R_v = central.poses()[order][:, :3, :3]
    stream = dynamic.imu[unit]
    try:
        alignment = ImuMarkerAlignment().estimate(stream.t, stream.gyro, central.t[order], w_R_v)
        markers = _frames_with_all_markers(static, unit)
        bracelet = BraceletCalibration(marker_size=static.subject.units[unit].marker_size).estimate(
            markers["central"], markers["left"], markers["right"]
        )
    except CalibrationError as e:
        raise CliError(str(e)) from None
    unit_T_imu = np.array(static.subject.units[unit].unit_T_imu, dtype=float)
    unit_T_imu[:3, :3] = alignment.v_R_imu_  # the translation cannot be observed from rotations
    doc = {
        "unit": unit,
        "unit_T_imu": _pose_table(unit_T_imu),
        "unit_T_left": _pose_table(bracelet.unit_T_left_),
        "unit_T_right": _pose_table(bracelet.unit_T_right_),
        "imu_to_camera_offset_s": alignment.time_offset_,
        "quality": {
            "alignment": alignment.report_,
            "bracelet": {k: v for k, v in bracelet.report_.items()},
            "note": "unit_T_imu translation is kept from the session subject: angular velocities do not observe it",
        },
    }
    atomic_write_text(out, tomli_w.dumps(doc))
    angle = np.rad2deg(Rotation.from_matrix(alignment.v_R_imu_).magnitude())
    print(
        f"{unit}: IMU-to-marker rotation {angle:.2f} deg, clock offset {1000 * alignment.time_offset_:.2f} ms, "
        f"angular-velocity residual {alignment.residual_rms_:.3f} rad/s; bracelet from "
        f"{bracelet.report_['left']['used_poses']} poses (flagged {bracelet.flagged_})"
    )
    print(f"wrote {out}")
    return 0


# ---------------------------------------------------------------------------- subject
def read_landmarks(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise CliError(f"{path}: landmark file not found")
    if path.suffix.lower() == ".toml":
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise CliError(f"{path}: not valid TOML ({e})") from None
        table = doc.get("landmarks", doc)
        return {k: np.asarray(v, dtype=float) for k, v in table.items() if isinstance(v, list)}
    table = read_csv(path)
    problems = list(table.problems)
    missing = [c for c in ("name", "x", "y", "z") if c not in table.header]
    if missing:
        raise CliError(f"{path}: line 1: missing column(s) {missing}; the header must be name,x,y,z (metres, R0)")
    xyz = np.column_stack([table.float_column(c, required=True, problems=problems) for c in ("x", "y", "z")])
    if problems:
        raise CliError("\n".join(problems))
    names = table.text_column("name")
    unknown = sorted(set(names.tolist()) - set(LANDMARK_NAMES))
    if unknown:
        raise CliError(f"{path}: unknown landmark name(s) {unknown}; expected {list(LANDMARK_NAMES)}")
    return {str(n): xyz[i] for i, n in enumerate(names)}


def static_unit_poses(session: Session) -> dict[str, np.ndarray]:
    """Average world pose of each unit over a static session, from its central markers and,
    through the bracelet transforms, its side markers."""
    out = {}
    for unit, placement in session.subject.units.items():
        obs = session.markers.for_unit(unit)
        if not len(obs):
            continue
        poses = obs.poses()
        w_T_unit = np.array([T @ np.linalg.inv(placement.unit_T_marker(str(role))) for T, role in zip(poses, obs.role)])
        R = Rotation.from_matrix(w_T_unit[:, :3, :3]).mean().as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = w_T_unit[:, :3, 3].mean(axis=0)
        out[unit] = T
    return out


def run_subject(args: argparse.Namespace) -> int:
    check_new_file(args.out, overwrite=args.overwrite)
    landmarks = read_landmarks(args.landmarks)
    static = _load_session(args.static)
    template = Subject.load(args.template) if args.template else static.subject
    try:
        cal = AnatomicalCalibration(hjc_method=args.hjc, template=template).calibrate(
            landmarks, static_unit_poses(static)
        )
    except CalibrationError as e:
        raise CliError(f"{args.landmarks}: {e}") from None
    subject = cal.subject_
    subject.name = args.name or static.name or subject.name
    doc = subject.to_dict()
    doc["calibration"] = {
        "method": "anatomical calibration from wand landmarks (paper Sec. II.B.2)",
        "static_joint_angles_deg": {
            name: float(np.rad2deg(v)) for name, v in zip(_angle_names(), cal.q_static_[_angle_indices()])
        },
        **{k: v for k, v in cal.report_.items()},
    }
    atomic_write_text(args.out, tomli_w.dumps(doc))
    r = cal.report_
    print(
        f"{subject.name}: pelvis width {100 * r['pelvis_width_m']:.1f} cm, femur {100 * r['femur_length_r']:.1f}/"
        f"{100 * r['femur_length_l']:.1f} cm, tibia {100 * r['tibia_length_r']:.1f}/{100 * r['tibia_length_l']:.1f} cm "
        f"(R/L), HJC by {args.hjc}"
    )
    print(f"wrote {args.out}")
    return 0


def _angle_indices() -> list[int]:
    from gaitsam.conventions import ROTATION_INDICES

    return ROTATION_INDICES.tolist()


def _angle_names() -> list[str]:
    from gaitsam.conventions import COORDINATE_NAMES

    return [COORDINATE_NAMES[i] for i in _angle_indices()]
