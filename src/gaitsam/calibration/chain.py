"""The calibration chain as functions of recorded data: what ``gaitsam calibrate`` runs.

Each function takes loaded recordings (sessions, wand rows, IMU samples) and returns its
result with a quality report, or raises :class:`~gaitsam.calibration.CalibrationError`
saying what to record instead.  The CLI (:mod:`gaitsam.cli.calibrate`) reads and writes the
files; benchmarks call these functions directly to swap one step's result for the truth.

Order of the chain (``docs/calibration.md`` has the operator's steps):

1. :func:`calibrate_unit` per unit: IMU-to-marker rotation and clock offset from the unit
   waved in view, bracelet transforms from static poses;
2. :func:`calibrate_wand`: the wand's tip from a pivot recording;
3. :func:`calibrate_subject`: landmarks and static postures (and optionally hip movements)
   into a :class:`~gaitsam.subject.Subject`;
4. :func:`apply_calibration`: a trial with that subject, the clock offset and the IMU
   intrinsics applied.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.anatomy import LANDMARK_NAMES, AnatomicalCalibration
from gaitsam.calibration.bracelet import BraceletCalibration
from gaitsam.calibration.functional_hjc import FunctionalHipCentre
from gaitsam.calibration.imu_intrinsics import ImuIntrinsics
from gaitsam.calibration.landmarks import Pointing, WandRows, average_pointings
from gaitsam.calibration.uncertainty import calibration_parameters, parameter_names
from gaitsam.calibration.unit_alignment import ImuMarkerAlignment
from gaitsam.calibration.unit_poses import mean_pose, require_imu_still, require_still, unit_pose_series
from gaitsam.conventions import UNIT_NAMES
from gaitsam.session import ImuStream, Session
from gaitsam.subject import Subject
from gaitsam.vision.dictionary import VisionError
from gaitsam.vision.wand import PivotCalibration

MAX_CLOCK_SPREAD_S = 0.010
"""The units' clock offsets must agree within this: a session carries one IMU-to-camera offset."""
MAX_POSTURE_SPREAD_DEG = 5.0
MAX_POSTURE_SPREAD_M = 0.015
"""A unit's pose on its segment must agree between static postures within these."""


# ============================================================================ units
@dataclass
class UnitCalibration:
    """One unit's rigid geometry and its IMU clock offset, with the quality of each step."""

    unit: str
    unit_T_imu: np.ndarray
    unit_T_left: np.ndarray
    unit_T_right: np.ndarray
    imu_to_camera_offset: float
    quality: dict = field(default_factory=dict)


def calibrate_unit(
    unit: str,
    dynamic: Session,
    static: Session,
    *,
    intrinsics: ImuIntrinsics | None = None,
    template: Subject | None = None,
) -> UnitCalibration:
    """IMU-to-marker rotation and clock offset (``dynamic``), bracelet transforms (``static``).

    ``intrinsics`` corrects the dynamic recording's gyroscope first.  ``template`` gives the
    nominal unit geometry (default: the static session's subject); the IMU's translation
    in the unit cannot be seen from rotations and is kept from it.
    """
    template = template if template is not None else static.subject
    if unit not in dynamic.imu:
        raise CalibrationError(f"the dynamic recording has no IMU stream for unit {unit}")
    placement = copy.deepcopy(template.units[unit])
    if unit in static.imu:
        # Held poses with moves between them: still a good part of the time (walking: never).
        require_imu_still(static.imu[unit], unit, "static bracelet poses", min_fraction=0.3)
    series = unit_pose_series(static.markers, unit, placement)
    still = require_still(series, unit, "static bracelet poses", min_runs=BraceletCalibration.min_poses)
    obs = static.markers.for_unit(unit)
    keys = set(zip(series.camera[still].tolist(), series.frame[still].tolist()))
    groups: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    poses = obs.poses()
    for k in range(len(obs)):
        key = (str(obs.camera[k]), int(obs.frame[k]))
        if key in keys:
            groups.setdefault(key, {})[str(obs.role[k])] = poses[k]
    complete = [g for g in groups.values() if {"central", "left", "right"} <= set(g)]
    if not complete:
        raise CalibrationError(
            f"no still frame of the static recording shows all three markers of {unit}; hold the unit face-on"
        )
    markers = {role: np.array([g[role] for g in complete]) for role in ("central", "left", "right")}
    bracelet = BraceletCalibration(marker_size=placement.marker_size).estimate(
        markers["central"], markers["left"], markers["right"]
    )
    placement.unit_T_left, placement.unit_T_right = bracelet.unit_T_left_, bracelet.unit_T_right_

    # The unit's orientation from all its markers (through the bracelet just found), in the
    # camera that saw it most: the alignment needs one camera's consecutive frames.
    stream = dynamic.imu[unit]
    gyro = stream.gyro if intrinsics is None else intrinsics.apply(stream.acc, stream.gyro)[1]
    moving = unit_pose_series(dynamic.markers, unit, placement)
    if len(moving) < 30:
        raise CalibrationError(f"only {len(moving)} camera frames of {unit} in the dynamic recording; need 30+")
    cams, counts = np.unique(moving.camera, return_counts=True)
    moving = moving.select(np.flatnonzero(moving.camera == cams[np.argmax(counts)]))
    alignment = ImuMarkerAlignment().estimate(stream.t, gyro, moving.t, moving.poses[:, :3, :3], moving.frame)
    unit_T_imu = np.array(placement.unit_T_imu, dtype=float)
    unit_T_imu[:3, :3] = alignment.v_R_imu_
    return UnitCalibration(
        unit=unit,
        unit_T_imu=unit_T_imu,
        unit_T_left=bracelet.unit_T_left_,
        unit_T_right=bracelet.unit_T_right_,
        imu_to_camera_offset=alignment.time_offset_,
        quality={
            "alignment": alignment.report_,
            "bracelet": dict(bracelet.report_),
            "static_frames_still": int(still.sum()),
            "static_frames": len(series),
            "note": "unit_T_imu translation is kept from the template: angular velocities do not observe it",
        },
    )


def apply_units(subject: Subject, units: list[UnitCalibration]) -> Subject:
    """A copy of ``subject`` with the units' calibrated IMU and bracelet transforms."""
    out = copy.deepcopy(subject)
    for u in units:
        if u.unit not in out.units:
            raise CalibrationError(f"unit calibration of {u.unit!r}: the subject has no such unit ({list(out.units)})")
        p = out.units[u.unit]
        p.unit_T_imu, p.unit_T_left, p.unit_T_right = u.unit_T_imu.copy(), u.unit_T_left.copy(), u.unit_T_right.copy()
    out.validate("unit calibrations")
    return out


def clock_offset(units: list[UnitCalibration]) -> tuple[float, dict]:
    """The session's IMU-to-camera offset: the mean of the units' (which must agree)."""
    offsets = np.array([u.imu_to_camera_offset for u in units])
    spread = float(offsets.max() - offsets.min()) if offsets.size else 0.0
    if spread > MAX_CLOCK_SPREAD_S:
        raise CalibrationError(
            f"the units' clock offsets differ by {1000 * spread:.1f} ms ({dict(zip([u.unit for u in units], offsets))}): "
            "a session has one IMU clock; recalibrate the unit whose offset stands out"
        )
    return float(offsets.mean()), {"per_unit_s": {u.unit: u.imu_to_camera_offset for u in units}, "spread_s": spread}


# ============================================================================ wand
def calibrate_wand(rows: WandRows) -> PivotCalibration:
    """The wand's tip (in its marker frame) from a pivot recording."""
    # A frame without the other IPPE solution offers its own pose twice.
    alt = np.where(np.isfinite(rows.alt_poses).all(axis=(1, 2))[:, None, None], rows.alt_poses, rows.poses)
    try:
        return PivotCalibration().calibrate(rows.poses, alt)
    except VisionError as e:
        raise CalibrationError(str(e)) from None


# ============================================================================ subject
@dataclass
class StaticPosture:
    """One static posture: its session and its landmarks (pointings, or positions).

    ``unit_poses``, when given, replaces the units' mean poses measured from the session
    (a benchmark putting the true poses in their place).
    """

    session: Session
    pointings: list[Pointing]
    source: str = "static posture"
    unit_poses: dict[str, np.ndarray] | None = None


def static_unit_poses(session: Session, subject: Subject, *, what: str = "static posture") -> tuple[dict, dict]:
    """Each unit's robust mean pose over the still frames of a static recording, and the
    pose series (for the pointings' instants).  A walking trial is refused."""
    poses, series_by_unit = {}, {}
    for unit in UNIT_NAMES:
        if unit not in subject.units:
            continue
        if unit in session.imu:
            require_imu_still(session.imu[unit], unit, what, min_fraction=0.8)
        series = unit_pose_series(session.markers, unit, subject.units[unit])
        if not len(series):
            continue
        # A standing subject is still for seconds: half-second blocks average the marker noise.
        still = require_still(series, unit, what, min_fraction=0.8, block_s=0.5)
        if still.sum() < 10:
            raise CalibrationError(f"{what}: unit {unit} is still in only {int(still.sum())} frames")
        poses[unit], _ = mean_pose(series.poses[still])
        series_by_unit[unit] = series.select(np.flatnonzero(still))
    return poses, series_by_unit


def _pose_at(series, t: float, half_window: float = 0.25) -> np.ndarray | None:
    near = np.abs(series.t - t) <= half_window
    if near.sum() < 2:
        return None
    return mean_pose(series.poses[near])[0]


def calibrate_subject(
    postures: list[StaticPosture],
    template: Subject,
    *,
    hjc_method: str = "bell",
    feet_flat: bool = False,
    hip_sessions: dict[str, Session] | None = None,
    hip_centres_unit: dict[str, np.ndarray] | None = None,
    uncertainty_samples: int = 0,
    seed: int = 0,
) -> tuple[Subject, dict]:
    """A :class:`Subject` from one or more static postures (averaged), with its report.

    ``hip_sessions`` (``{"r": ..., "l": ...}``) give the functional hip centres
    (``hjc_method="functional"``); ``hip_centres_unit`` gives them directly (in the sacrum
    unit's frame).  With ``uncertainty_samples`` the report's ``uncertainty`` holds the
    standard deviation of every calibrated quantity (:func:`calibration_uncertainty`).
    """
    if not postures:
        raise CalibrationError("no static posture given")
    report: dict = {"postures": [], "hjc_method": hjc_method, "feet_flat": feet_flat}
    if hjc_method == "functional" and hip_centres_unit is None:
        if not hip_sessions or set(hip_sessions) != {"r", "l"}:
            raise CalibrationError("the functional hip joint centres need a hip movement of each leg (r and l)")
        hip_centres_unit, report["functional_hjc"] = functional_hip_centres(hip_sessions, template)
    cals, inputs = [], []
    for posture in postures:
        unit_poses, series = static_unit_poses(posture.session, template, what=f"static posture {posture.source}")
        if posture.unit_poses is not None:
            unit_poses = {**unit_poses, **posture.unit_poses}
        missing = [u for u in UNIT_NAMES if u not in unit_poses]
        if missing:
            raise CalibrationError(f"{posture.source}: unit(s) {missing} never seen; each unit must be in view")
        pose_at = (lambda t, s=series["sacrum"]: _pose_at(s, t)) if "sacrum" in series else None
        landmarks, spread = average_pointings(
            posture.pointings, pose_at=pose_at, reference_pose=unit_poses["sacrum"], source=posture.source
        )
        cal = AnatomicalCalibration(hjc_method=hjc_method, template=template, feet_flat=feet_flat).calibrate(
            landmarks, unit_poses, hip_centres_unit=hip_centres_unit
        )
        cals.append(cal)
        inputs.append((landmarks, spread, unit_poses))
        report["postures"].append({"source": posture.source, "landmarks": spread, **cal.report_})
    subject, combined = combine_postures(cals)
    report["combined"] = combined
    report["static_joint_angles_deg"] = [np.rad2deg(c.q_static_).tolist() for c in cals]
    if uncertainty_samples > 0:
        fits = report.get("functional_hjc") or {}
        report["uncertainty"] = calibration_uncertainty(
            subject,
            inputs,
            template,
            hjc_method=hjc_method,
            feet_flat=feet_flat,
            hip_centres_unit=hip_centres_unit,
            hip_centre_covariance={s: np.asarray(f["centre_covariance_m2"]) for s, f in fits.items()} or None,
            samples=uncertainty_samples,
            seed=seed,
        )
        if "covariance" in report["uncertainty"]:
            subject.calibration_uncertainty = report["uncertainty"]
    return subject, report


PALPATION_BIAS_STD_M = 0.005
"""Prior of the examiner's fixed placement error per landmark and axis, which repeated pointing
cannot see (two examiners' marks differ by 12–25 mm: Simpson et al. 1993; Della Croce et al. 1999)."""
POINTING_STD_M = 0.004
"""Prior of one pointing's error per axis when a landmark was pointed once (one examiner's repeated
marks fall 8 mm apart)."""
HJC_STD_M = {"bell": 0.010, "harrington": 0.007, "functional": 0.006}
"""Per axis: the regressions' miss of the true centre (Harrington against CT: 12.3 ± 5.9 mm,
Mantovani et al. 2016; Bell's larger), and the functional fit's with the sacrum's soft tissue and
marker noise (``scripts/bench_calibration.py``).  For the functional centre it is the systematic
part, which the fit's residuals cannot show (the sacrum's soft tissue moves with the leg, smoothly:
on seed 1 the right centre erred by 8 mm laterally against the fit's own 0.8 mm), and the fit's
covariance is added to it (5-8x larger along the leg than across it: 4-9 mm on seed 1)."""
STATIC_POSE_STD = (np.deg2rad(0.3), 0.001)
"""Rotation (rad) and position (m) of a unit's mean static pose: the soft tissue's state when standing."""


def flat_foot_angles(cal: AnatomicalCalibration) -> dict[str, np.ndarray]:
    """Per side, the (ankle, subtalar) angles (rad) that would put the foot flat on the floor in
    ``cal``'s static posture: how far the paper's assumption (static ankle angles zero, the foot
    frame the tibia's) is from a foot standing flat.  NaN where no flat foot is within reach."""
    from gaitsam.conventions import COORDINATE_INDEX
    from gaitsam.model import LowerLimbModel

    try:
        q_flat = AnatomicalCalibration._feet_flat(LowerLimbModel(cal.subject_), cal.q_static_)
    except CalibrationError:
        return {s: np.full(2, np.nan) for s in ("r", "l")}
    return {
        s: (q_flat - cal.q_static_)[[COORDINATE_INDEX[f"ankle_angle_{s}"], COORDINATE_INDEX[f"subtalar_angle_{s}"]]]
        for s in ("r", "l")
    }


def _assume_ankle_angles(cal: AnatomicalCalibration, unit_poses: dict, angles: dict[str, np.ndarray]) -> None:
    """``cal``'s heel units placed on feet whose static (ankle, subtalar) angles were ``angles``
    instead of the zero the paper's procedure assumes (in place)."""
    from gaitsam.conventions import COORDINATE_INDEX
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(cal.subject_)
    for side, a in angles.items():
        q = np.array(cal.q_static_, dtype=float)
        q[[COORDINATE_INDEX[f"ankle_angle_{side}"], COORDINATE_INDEX[f"subtalar_angle_{side}"]]] += a
        placement = cal.subject_.units[f"heel_{side}"]
        placement.segment_T_unit = np.linalg.inv(model.segment_pose(q, placement.segment)) @ np.asarray(
            unit_poses[f"heel_{side}"], dtype=float
        )


def calibration_uncertainty(
    subject: Subject,
    inputs: list[tuple[dict, dict, dict]],
    template: Subject,
    *,
    hjc_method: str,
    feet_flat: bool,
    hip_centres_unit: dict[str, np.ndarray] | None,
    hip_centre_covariance: dict[str, np.ndarray] | None = None,
    samples: int = 50,
    seed: int = 0,
) -> dict:
    """Standard deviations of the calibrated quantities, by Monte Carlo through the calibration.

    Each sample perturbs the inputs by what is known of their errors and calibrates again:
    every landmark by the palpation prior (:data:`PALPATION_BIAS_STD_M`, the same in every
    posture) and by its pointings' standard error (from their spread when pointed more than
    once, else :data:`POINTING_STD_M`), the hip centres by :data:`HJC_STD_M` (functional ones by
    it plus their sphere fit's own covariance, ``hip_centre_covariance`` in the sacrum unit's frame,
    when given: :func:`gaitsam.calibration.functional_hjc.sphere_fit_covariance`), the units' static
    poses by :data:`STATIC_POSE_STD`.  Without ``feet_flat`` (the paper's foot frame, the tibia's)
    each sample also places the heel units on feet at ``±a`` static (ankle, subtalar) angles, ``a``
    those of a foot standing flat (:func:`flat_foot_angles`): the paper assumes them zero, a bias
    no perturbation of the landmarks shows (``scripts/bench_calibration_consistency.py``: the
    heel rotations' errors were 4-11 σ without it).  The spread of the results about ``subject``
    is the calibration's uncertainty: what the priors of calibration variables in an estimator need.

    Returns per unit ``rotation_std_deg`` (about the segment's axes) and ``position_std_mm``,
    per side ``femur_length_std_mm``, ``tibia_length_std_mm`` and ``hip_centre_std_mm`` (in the
    sacrum unit's frame, where the estimator uses it), the samples used, and ``covariance``:
    the samples' full covariance about ``subject`` (``parameters``: the names of
    :func:`gaitsam.calibration.uncertainty.parameter_names`, in rad and m; ``matrix``), which
    carries the correlations (a hip centre and its femur length) the estimate's bands need
    (:mod:`gaitsam.calibration.uncertainty`).
    """
    from gaitsam.calibration.anatomy import AnatomicalCalibration

    rng = np.random.default_rng([seed, 16])
    names = list(inputs[0][0])
    method = "functional" if hip_centres_unit is not None else hjc_method
    assumption = None
    if not feet_flat:
        # The paper's foot frame is the tibia's: the standing ankle angles are taken as zero.  A
        # subject standing on the floor has the feet flat, at the angles flat_foot_angles finds;
        # the assumption errs by those (a bias the spread of the landmarks does not show), drawn
        # as ±a per side so that its second moment about the estimate is a aᵀ.
        nominal = [
            AnatomicalCalibration(hjc_method=hjc_method, template=template).calibrate(
                lm, poses, hip_centres_unit=hip_centres_unit
            )
            for lm, _, poses in inputs
        ]
        assumption = [flat_foot_angles(c) for c in nominal]
    hjc_draw = {}  # per side, L with L Lᵀ the functional centre's covariance
    for side in hip_centres_unit or {}:
        # The systematic part (HJC_STD_M) plus the fit's own, which is much larger along the leg.
        cov = np.eye(3) * HJC_STD_M["functional"] ** 2
        fit = (hip_centre_covariance or {}).get(side)
        if fit is not None:
            cov = cov + 0.5 * (np.asarray(fit, dtype=float) + np.asarray(fit, dtype=float).T)
        hjc_draw[side] = np.linalg.cholesky(cov + 1e-12 * np.eye(3))
    results = []
    for _ in range(samples):
        sign = {s: rng.normal() for s in ("r", "l")}
        bias = {n: rng.normal(0.0, PALPATION_BIAS_STD_M, 3) for n in names}
        hjc = None
        if hip_centres_unit is not None:
            hjc = {s: np.asarray(c) + hjc_draw[s] @ rng.normal(size=3) for s, c in hip_centres_unit.items()}
        cals = []
        try:
            for landmarks, spread, unit_poses in inputs:
                lm = {}
                for n, x in landmarks.items():
                    se = (spread.get(n) or {}).get("standard_error_mm")
                    se = POINTING_STD_M * np.sqrt(3.0) if se is None else 1e-3 * se
                    lm[n] = x + bias[n] + rng.normal(0.0, se / np.sqrt(3.0), 3)
                poses = {}
                for u, T in unit_poses.items():
                    d = np.eye(4)
                    d[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, STATIC_POSE_STD[0], 3)).as_matrix()
                    d[:3, 3] = rng.normal(0.0, STATIC_POSE_STD[1], 3)
                    poses[u] = T @ d
                cal = AnatomicalCalibration(hjc_method=hjc_method, template=template, feet_flat=feet_flat)
                cal.calibrate(lm, poses, hip_centres_unit=hjc)
                if assumption is not None:
                    a = assumption[len(cals)]
                    _assume_ankle_angles(cal, poses, {s: sign[s] * np.nan_to_num(a[s]) for s in a})
                cals.append(cal)
            sample, _ = combine_postures(cals)
        except CalibrationError:
            continue  # a perturbation the calibration refuses (a foot beyond 25°) is not a sample
        if hip_centres_unit is None:
            # The regression's own miss, on top of the landmarks' effect on it.
            for side in ("r", "l"):
                d = rng.normal(0.0, HJC_STD_M[method], 3)
                setattr(sample, f"hip_centre_{side}", sample.hip_centre(side) + d)
                setattr(sample, f"femur_length_{side}", sample.femur_length(side) + d[1])
        results.append(sample)
    if len(results) < max(5, samples // 2):
        return {"samples": len(results), "note": "too few samples were accepted to estimate the spread"}
    out: dict = {
        "samples": len(results),
        "method": "Monte Carlo through the calibration (priors in gaitsam.calibration.chain)",
    }
    if assumption is not None:
        out["assumed_zero_ankle_angles_error_deg"] = {
            s: np.rad2deg(np.mean([a[s] for a in assumption], axis=0)).tolist() for s in ("r", "l")
        }
    for unit, ref in subject.units.items():
        R_seg = ref.segment_T_unit[:3, :3]
        rot = [
            Rotation.from_matrix(
                R_seg @ (ref.segment_T_unit[:3, :3].T @ r.units[unit].segment_T_unit[:3, :3]) @ R_seg.T
            ).as_rotvec()
            for r in results
        ]
        pos = [r.units[unit].segment_T_unit[:3, 3] - ref.segment_T_unit[:3, 3] for r in results]
        out[unit] = {
            "rotation_std_deg": np.rad2deg(np.sqrt(np.mean(np.square(rot), axis=0))).tolist(),
            "position_std_mm": (1000 * np.sqrt(np.mean(np.square(pos), axis=0))).tolist(),
        }
    for side in ("r", "l"):

        def in_sacrum(s, side=side):
            return (np.linalg.inv(s.units["sacrum"].segment_T_unit) @ np.r_[s.hip_centre(side), 1.0])[:3]

        h = np.array([in_sacrum(r) - in_sacrum(subject) for r in results])
        out[f"hip_centre_{side}_std_mm"] = (1000 * np.sqrt(np.mean(h**2, axis=0))).tolist()
        for seg in ("femur", "tibia"):
            d = np.array(
                [getattr(r, f"{seg}_length_{side}") - getattr(subject, f"{seg}_length_{side}") for r in results]
            )
            out[f"{seg}_length_{side}_std_mm"] = float(1000 * np.sqrt(np.mean(d**2)))
    theta = np.array([calibration_parameters(r, subject) for r in results])
    out["covariance"] = {
        "parameters": parameter_names(tuple(subject.units)),
        "units": "rad for rotations, m for positions and lengths",
        "matrix": (theta.T @ theta / len(results)).tolist(),
    }
    return out


def combine_postures(cals: list[AnatomicalCalibration]) -> tuple[Subject, dict]:
    """One subject from several postures' calibrations: poses on the segments averaged on
    SE(3), lengths and hip centres averaged; their spread between postures reported."""
    subject = copy.deepcopy(cals[0].subject_)
    n = len(cals)
    report: dict = {"postures": n}
    if n == 1:
        return subject, report
    for attr in ("femur_length_r", "femur_length_l", "tibia_length_r", "tibia_length_l"):
        values = np.array([getattr(c.subject_, attr) for c in cals])
        setattr(subject, attr, float(values.mean()))
        report[f"{attr}_spread_mm"] = float(1000 * values.std(ddof=1))
    for side in ("r", "l"):
        values = np.array([c.subject_.hip_centre(side) for c in cals])
        setattr(subject, f"hip_centre_{side}", values.mean(axis=0))
        report[f"hip_centre_{side}_spread_mm"] = float(
            1000 * np.sqrt(np.mean(np.sum((values - values.mean(0)) ** 2, 1)))
        )
    for unit in subject.units:
        T = np.array([c.subject_.units[unit].segment_T_unit for c in cals])
        R = Rotation.from_matrix(T[:, :3, :3])
        mean = R.mean()
        rot_dev = np.rad2deg((mean.inv() * R).magnitude())
        pos_dev = np.linalg.norm(T[:, :3, 3] - T[:, :3, 3].mean(0), axis=1)
        rms_rot, rms_pos = float(np.sqrt(np.mean(rot_dev**2))), float(np.sqrt(np.mean(pos_dev**2)))
        if rms_rot > MAX_POSTURE_SPREAD_DEG or rms_pos > MAX_POSTURE_SPREAD_M:
            raise CalibrationError(
                f"unit {unit}'s pose on its segment differs between the {n} static postures by {rms_rot:.1f} deg / "
                f"{1000 * rms_pos:.0f} mm RMS: the unit moved on the body between them, or a landmark is wrong; "
                "re-strap the unit and record the postures again"
            )
        Tm = np.eye(4)
        Tm[:3, :3] = mean.as_matrix()
        Tm[:3, 3] = T[:, :3, 3].mean(axis=0)
        subject.units[unit].segment_T_unit = Tm
        report[f"{unit}_spread_deg"] = rms_rot
        report[f"{unit}_spread_mm"] = 1000 * rms_pos
    subject.validate("combined static postures")
    return subject, report


PELVIS_SMOOTHING_S = 0.15
"""The sacrum unit's pose under each heel frame is the mean of its poses within ± this."""


def functional_hip_centres(hip_sessions: dict[str, Session], template: Subject) -> tuple[dict, dict]:
    """Each hip centre in the sacrum unit's frame from its hip movement (:mod:`.functional_hjc`).

    The heel unit's position is expressed in the sacrum unit's frame at each frame.  A 1°
    error of the sacrum's orientation moves a point 0.9 m away by 16 mm, and a marker's
    orientation is noisy by about that much per frame, so the sacrum pose used is the
    robust mean of both cameras' poses within ±:data:`PELVIS_SMOOTHING_S` (the pelvis
    barely moves while the leg swings: sway and soft tissue are slower than that).
    """
    centres, report = {}, {}
    for side, session in hip_sessions.items():
        sacrum = unit_pose_series(session.markers, "sacrum", template.units["sacrum"])
        heel = unit_pose_series(session.markers, f"heel_{side}", template.units[f"heel_{side}"])
        if not len(sacrum) or not len(heel):
            raise CalibrationError(f"hip movement {side}: the sacrum or the heel_{side} unit is never seen")
        order = np.argsort(sacrum.t)
        t_s, poses_s = sacrum.t[order], sacrum.poses[order]
        lo = np.searchsorted(t_s, heel.t - PELVIS_SMOOTHING_S)
        hi = np.searchsorted(t_s, heel.t + PELVIS_SMOOTHING_S, side="right")
        x = []
        for j in np.flatnonzero(hi - lo >= 3):
            S, _ = mean_pose(poses_s[lo[j] : hi[j]])
            x.append(S[:3, :3].T @ (heel.poses[j, :3, 3] - S[:3, 3]))
        fit = FunctionalHipCentre().estimate(np.asarray(x).reshape(-1, 3), side=side)
        centres[side] = fit.hip_centre_
        report[side] = fit.report_
    return centres, report


# ============================================================================ trial
def apply_calibration(
    session: Session,
    *,
    subject: Subject | None = None,
    imu_to_camera_offset: float | None = None,
    intrinsics: dict[str, ImuIntrinsics] | None = None,
) -> Session:
    """A copy of a trial with the calibrated subject, clock offset and IMU intrinsics.

    ``intrinsics`` apply to raw IMU streams only: a session whose metadata says its IMU is
    already calibrated (``imu_stream = "calibrated"``) is refused.
    """
    out = copy.copy(session)
    out.metadata = dict(session.metadata)
    if subject is not None:
        missing = [u for u in session.imu if u not in subject.units]
        if missing:
            raise CalibrationError(f"the calibrated subject has no placement for unit(s) {missing} of the trial")
        out.subject = copy.deepcopy(subject)
    if imu_to_camera_offset is not None:
        out.imu_to_camera_offset = float(imu_to_camera_offset)
    if intrinsics:
        if str(session.metadata.get("imu_stream", "raw")) == "calibrated":
            raise CalibrationError(
                "the trial's IMU streams are already intrinsically calibrated (session.toml imu_stream = "
                "'calibrated'); applying the IMU calibration again would correct them twice"
            )
        out.imu = dict(session.imu)
        for unit, cal in intrinsics.items():
            if unit not in session.imu:
                raise CalibrationError(f"IMU calibration for unit {unit}: the trial has no such IMU stream")
            s = session.imu[unit]
            acc, gyro = cal.apply(s.acc, s.gyro)
            out.imu[unit] = ImuStream(t=s.t.copy(), acc=acc, gyro=gyro)
        out.metadata["imu_stream"] = "calibrated"
        out.metadata["imu_intrinsics"] = "gaitsam calibrate imu (Tedaldi 2014)"
    return out


__all__ = [
    "LANDMARK_NAMES",
    "StaticPosture",
    "UnitCalibration",
    "apply_calibration",
    "apply_units",
    "calibrate_subject",
    "calibrate_unit",
    "calibrate_wand",
    "clock_offset",
    "combine_postures",
    "functional_hip_centres",
    "static_unit_poses",
]
