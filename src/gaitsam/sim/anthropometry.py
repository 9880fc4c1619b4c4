"""Simulated subjects: sampled anthropometrics and the subject calibration would estimate.

The true subject's segment lengths scale with stature (Winter 2009, Table 4.1:
thigh 0.245 H, leg 0.246 H, foot 0.152 H) with a per-person spread; the pelvis
width (inter-ASIS) and depth (mid-ASIS to mid-PSIS) scale likewise, and the hip
joint centres follow a published regression in the pelvis frame (origin mid-ASIS,
X forward, Y up, Z right):

- Harrington et al. 2007, J Biomech 40:595 (mm): x = −0.24 PD − 9.9,
  y = −0.30 PW − 10.9, z = ±(0.33 PW + 7.3);
- Bell, Pedersen & Brand 1990, J Biomech 23:617: x = −0.19 PW, y = −0.30 PW,
  z = ±0.36 PW.

The VIMUs sit on the mid-PSIS and on the posterior heels (paper Fig. 1) with a
random placement.  :func:`calibrated_subject` then perturbs that truth by the
errors of the paper's calibration chain (Sec. II.B): anatomical landmarks and
Bell's regression (joint centres, segment lengths), the static posture
(sensor-to-segment pose) and the VIMU calibration (IMU-to-marker rotation,
side-marker transforms).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.conventions import DEG2RAD
from gaitsam.subject import Subject, default_units

HJC_METHODS = ("harrington", "bell")


@dataclass
class AnthropometryConfig:
    """How the true subject is drawn.

    Attributes
    ----------
    height, height_std : float
        Stature mean and spread (m); ``height_std = 0`` keeps ``height``.
    segment_ratio_cv : float
        Person-to-person spread of each segment/stature ratio (relative).
    asymmetry_cv : float
        Left/right spread of the segment lengths (relative).
    pelvis_width_ratio, pelvis_depth_ratio : float
        Inter-ASIS width and ASIS–PSIS depth over stature.
    hjc_method : str
        ``"harrington"`` or ``"bell"``.
    hjc_residual_std : float
        How far (m, per axis and side) the person's hip joint centres lie from the
        regression: Harrington's equations miss the CT-measured centre by 12.3 ± 5.9 mm
        (Mantovani, Ng & Lamontagne 2016, Gait Posture 44:48), about 7 mm per axis.  Drawn
        from a stream of its own, so that every other draw is unchanged.
    sacrum_position_std, heel_position_std : float
        Spread of where the units are strapped (m).
    placement_rotation_std_deg : float
        Spread of the units' orientation on their segment (deg).
    """

    height: float = 1.75
    height_std: float = 0.0
    segment_ratio_cv: float = 0.03
    asymmetry_cv: float = 0.01
    pelvis_width_ratio: float = 0.137
    pelvis_depth_ratio: float = 0.090
    hjc_method: str = "harrington"
    hjc_residual_std: float = 0.0
    sacrum_position_std: float = 0.005
    heel_position_std: float = 0.003
    placement_rotation_std_deg: float = 3.0


@dataclass
class CalibrationErrorConfig:
    """Errors between the true subject and the one calibration estimates (1 σ).

    Attributes
    ----------
    segment_length_std : float
        Error of a joint centre taken as the midpoint of two palpated landmarks (knee
        epicondyles, malleoli; about 3 mm, m).  The femur length is |HJC − KJC|, so
        its error is the vertical hip-centre error plus this one; the tibia length
        carries this one only.
    joint_centre_std : float
        Hip joint centres per axis (m): Bell's regression is off by about 1–2 cm.
        Its vertical part moves the calibrated knee with it (the femur is measured
        from the hip centre), so it does not change the pelvis-to-knee chain.
    landmark_std : float
        Heel and toe points (m).
    unit_position_std, unit_rotation_std_deg : float
        Sensor-to-segment pose from the static posture (m, deg).
    imu_rotation_std_deg : float
        IMU-to-central-marker rotation (deg).
    bracelet_position_std, bracelet_rotation_std_deg : float
        Side-marker transforms of the bracelet (m, deg).
    """

    segment_length_std: float = 0.0
    joint_centre_std: float = 0.0
    landmark_std: float = 0.0
    unit_position_std: float = 0.0
    unit_rotation_std_deg: float = 0.0
    imu_rotation_std_deg: float = 0.0
    bracelet_position_std: float = 0.0
    bracelet_rotation_std_deg: float = 0.0


def hip_joint_centre(pelvis_width: float, pelvis_depth: float, method: str = "harrington") -> np.ndarray:
    """Right hip joint centre in the pelvis frame (m); mirror z for the left."""
    if method == "harrington":
        pw, pd = 1000.0 * pelvis_width, 1000.0 * pelvis_depth
        return np.array([-0.24 * pd - 9.9, -0.30 * pw - 10.9, 0.33 * pw + 7.3]) / 1000.0
    if method == "bell":
        return np.array([-0.19, -0.30, 0.36]) * pelvis_width
    raise ValueError(f"hjc_method must be one of {HJC_METHODS}, got {method!r}")


def _pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _random_rotation(rng: np.random.Generator, std_deg: float) -> np.ndarray:
    return Rotation.from_rotvec(rng.normal(0.0, std_deg * DEG2RAD, 3)).as_matrix()


def _perturb_pose(T: np.ndarray, rng: np.random.Generator, position_std: float, rotation_std_deg: float) -> np.ndarray:
    """``T · [R(δθ), δp]``: a perturbation expressed in the pose's own frame."""
    return T @ _pose(_random_rotation(rng, rotation_std_deg), rng.normal(0.0, position_std, 3))


def sample_subject(
    config: AnthropometryConfig,
    rng: np.random.Generator,
    name: str = "simulated",
    measures: dict[str, float] | None = None,
) -> Subject:
    """Draw a true subject (skeleton and VIMU placement).

    ``measures``, when given, receives ``height``, ``pelvis_width`` and ``pelvis_depth``
    (m), which the :class:`Subject` itself does not hold.
    """
    H = config.height + (rng.normal(0.0, config.height_std) if config.height_std > 0 else 0.0)

    def ratio(mean: float) -> float:
        return mean * (1.0 + rng.normal(0.0, config.segment_ratio_cv)) if config.segment_ratio_cv > 0 else mean

    def side_pair(length: float) -> tuple[float, float]:
        if config.asymmetry_cv <= 0:
            return length, length
        d = rng.normal(0.0, config.asymmetry_cv) * length / 2.0
        return length + d, length - d

    femur_r, femur_l = side_pair(ratio(0.245) * H)
    tibia_r, tibia_l = side_pair(ratio(0.246) * H)
    foot_scale = ratio(0.152) * H / (0.152 * 1.75)
    pelvis_width = ratio(config.pelvis_width_ratio) * H
    pelvis_depth = ratio(config.pelvis_depth_ratio) * H
    hjc = hip_joint_centre(pelvis_width, pelvis_depth, config.hjc_method)
    hjc_r, hjc_l = hjc, hjc * np.array([1.0, 1.0, -1.0])
    if config.hjc_residual_std > 0:
        # A stream spawned from the subject's, drawn from only here: the other draws stay.
        residual = np.random.default_rng(rng.bit_generator.seed_seq.spawn(1)[0])
        hjc_r = hjc_r + residual.normal(0.0, config.hjc_residual_std, 3)
        hjc_l = hjc_l + residual.normal(0.0, config.hjc_residual_std, 3)
    if measures is not None:
        measures.update(height=float(H), pelvis_width=float(pelvis_width), pelvis_depth=float(pelvis_depth))
    reference = Subject()
    subject = Subject(
        name=name,
        hip_centre_r=hjc_r,
        hip_centre_l=hjc_l,
        femur_length_r=femur_r,
        femur_length_l=femur_l,
        tibia_length_r=tibia_r,
        tibia_length_l=tibia_l,
        heel_point_r=reference.heel_point_r * foot_scale,
        heel_point_l=reference.heel_point_l * foot_scale,
        toe_point_r=reference.toe_point_r * foot_scale,
        toe_point_l=reference.toe_point_l * foot_scale,
        units=default_units(),
        height=H,
        mass=reference.mass * (H / 1.75) ** 2,
    )
    # Units: the sacrum unit on the mid-PSIS (pelvis depth behind mid-ASIS, plus the
    # unit's own thickness); the heel units on the posterior heel, scaled with the foot.
    sacrum = subject.units["sacrum"]
    p = sacrum.segment_T_unit[:3, 3].copy()
    p[0] = -pelvis_depth - 0.015
    sacrum.segment_T_unit[:3, 3] = p
    for unit_name, unit in subject.units.items():
        if unit_name != "sacrum":
            unit.segment_T_unit[:3, 3] *= foot_scale
        pos_std = config.sacrum_position_std if unit_name == "sacrum" else config.heel_position_std
        unit.segment_T_unit = _perturb_pose(unit.segment_T_unit, rng, pos_std, config.placement_rotation_std_deg)
    subject.validate()
    return subject


def calibrated_subject(truth: Subject, errors: CalibrationErrorConfig, rng: np.random.Generator) -> Subject:
    """The subject a calibration would estimate: ``truth`` plus the configured errors.

    With every error at zero the result equals ``truth`` (a deep copy).
    """
    est = copy.deepcopy(truth)
    e = errors
    for side in ("r", "l"):
        d_hjc = rng.normal(0.0, e.joint_centre_std, 3)
        setattr(est, f"hip_centre_{side}", truth.hip_centre(side) + d_hjc)
        # Femur length = |HJC − KJC| (paper Sec. II.B.4): a hip centre estimated higher
        # (d_hjc[1] > 0) lengthens the calibrated femur one for one, so the pelvis-to-knee
        # chain only carries the knee-landmark midpoint error.
        femur = truth.femur_length(side) + d_hjc[1] + rng.normal(0.0, e.segment_length_std)
        setattr(est, f"femur_length_{side}", float(femur))
        tibia = truth.tibia_length(side) + rng.normal(0.0, e.segment_length_std)
        setattr(est, f"tibia_length_{side}", float(tibia))
        setattr(est, f"heel_point_{side}", truth.heel_point(side) + rng.normal(0.0, e.landmark_std, 3))
        setattr(est, f"toe_point_{side}", truth.toe_point(side) + rng.normal(0.0, e.landmark_std, 3))
    for unit in est.units.values():
        unit.segment_T_unit = _perturb_pose(unit.segment_T_unit, rng, e.unit_position_std, e.unit_rotation_std_deg)
        unit.unit_T_imu = _perturb_pose(unit.unit_T_imu, rng, 0.0, e.imu_rotation_std_deg)
        unit.unit_T_left = _perturb_pose(unit.unit_T_left, rng, e.bracelet_position_std, e.bracelet_rotation_std_deg)
        unit.unit_T_right = _perturb_pose(unit.unit_T_right, rng, e.bracelet_position_std, e.bracelet_rotation_std_deg)
    est.name = f"{truth.name}_calibrated"
    est.validate()
    return est
