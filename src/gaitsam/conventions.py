"""The one source of truth for frames, units, names, orders and signs.

Every other module imports its constants and conversions from here; no module
converts units or quaternion orders on its own (docs/architecture.md, "Conventions").

Frames
------
World frame ``R0`` is the OpenSim ground frame: X forward (walking direction),
Y up, Z right. Gravity is ``(0, -9.81, 0)`` m/s².

A VIMU's frame is its central marker's frame (``R_v``).  Marker frames follow
OpenCV's ArUco convention: origin at the marker centre, Z out of the printed
face, X to the right of the printed image and Y up it.  The IMU frame and the
two side markers are tied to the central marker by calibrated rigid
transforms (paper Fig. 3).

Names carry frames: ``w_T_pelvis`` is the 4×4 pose of the pelvis in world,
``v_T_imu`` the IMU in the VIMU (central marker) frame, ``imu_R_marker`` a
rotation.

Units
-----
SI inside the program (m, s, rad).  Degrees and centimetres appear only at the
edges (``.mot`` files with ``inDegrees=yes``, plots, reports, metric tables).

Quaternions
-----------
Scalar-first ``(w, x, y, z)`` in files and in the public API.  Pinocchio and
SciPy use ``(x, y, z, w)``: the conversions below are the only place the two
orders meet.

Twists
------
Pinocchio orders spatial vectors ``[v; ω]``; GTSAM's Pose3 tangent is
``[ω; v]``.  :func:`pin_to_gtsam_twist` and :func:`gtsam_to_pin_twist` are the
one place where the two meet.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from scipy.spatial.transform import Rotation

# --------------------------------------------------------------------------- frames
GRAVITY_MAGNITUDE: Final = 9.81
GRAVITY: Final = np.array([0.0, -GRAVITY_MAGNITUDE, 0.0])
"""Gravity in R0 (m/s²): Y is up."""

FORWARD_AXIS: Final = 0  # X
UP_AXIS: Final = 1  # Y
RIGHT_AXIS: Final = 2  # Z

# --------------------------------------------------------------------------- coordinates
COORDINATE_NAMES: Final[tuple[str, ...]] = (
    "pelvis_tilt",
    "pelvis_list",
    "pelvis_rotation",
    "pelvis_tx",
    "pelvis_ty",
    "pelvis_tz",
    "hip_flexion_r",
    "hip_adduction_r",
    "hip_rotation_r",
    "knee_angle_r",
    "ankle_angle_r",
    "subtalar_angle_r",
    "hip_flexion_l",
    "hip_adduction_l",
    "hip_rotation_l",
    "knee_angle_l",
    "ankle_angle_l",
    "subtalar_angle_l",
)
"""The 18 generalised coordinates, OpenSim Gait2392 names, in gaitsam's order."""

N_DOF: Final = len(COORDINATE_NAMES)
COORDINATE_INDEX: Final[dict[str, int]] = {name: i for i, name in enumerate(COORDINATE_NAMES)}

TRANSLATION_COORDINATES: Final = ("pelvis_tx", "pelvis_ty", "pelvis_tz")
TRANSLATION_INDICES: Final = np.array([COORDINATE_INDEX[n] for n in TRANSLATION_COORDINATES])
ROTATION_INDICES: Final = np.array([i for i in range(N_DOF) if i not in set(TRANSLATION_INDICES.tolist())])
"""Indices of the 15 angular coordinates (rad inside, deg at the edges)."""

PELVIS_INDICES: Final = np.arange(0, 6)
RIGHT_LEG_INDICES: Final = np.arange(6, 12)
LEFT_LEG_INDICES: Final = np.arange(12, 18)
LEG_INDICES: Final = np.arange(6, 18)

LEG_JOINT_NAMES: Final = (
    "hip_flexion",
    "hip_adduction",
    "hip_rotation",
    "knee_angle",
    "ankle_angle",
    "subtalar_angle",
)
SIDES: Final = ("r", "l")


def is_angular(name: str) -> bool:
    """True for a rotational coordinate (rad), False for a pelvis translation (m)."""
    return name not in TRANSLATION_COORDINATES


# --------------------------------------------------------------------------- paper order
PAPER_ORDER: Final[tuple[str, ...]] = (
    # θ1–θ6: pelvis.  Table I lists the translations as "Y θ1, X θ2, Z θ3"; we map the
    # letters literally onto R0's axes.  θ4–θ6 are tilt, obliquity (list), rotation.
    "pelvis_ty",
    "pelvis_tx",
    "pelvis_tz",
    "pelvis_tilt",
    "pelvis_list",
    "pelvis_rotation",
    # θ7–θ12: left leg (hip flexion, abduction, rotation, knee, ankle flexion, inversion).
    "hip_flexion_l",
    "hip_adduction_l",
    "hip_rotation_l",
    "knee_angle_l",
    "ankle_angle_l",
    "subtalar_angle_l",
    # θ13–θ18: right leg.
    "hip_flexion_r",
    "hip_adduction_r",
    "hip_rotation_r",
    "knee_angle_r",
    "ankle_angle_r",
    "subtalar_angle_r",
)
"""Coordinate names in the paper's θ1..θ18 order (Sec. II.A, Table I)."""

PAPER_TO_GAITSAM: Final = np.array([COORDINATE_INDEX[n] for n in PAPER_ORDER])
"""``q_gaitsam[PAPER_TO_GAITSAM] == theta_paper``."""
GAITSAM_TO_PAPER: Final = np.argsort(PAPER_TO_GAITSAM)
"""``theta_paper[GAITSAM_TO_PAPER] == q_gaitsam``."""


def to_paper_order(q: np.ndarray) -> np.ndarray:
    """Reorder the last axis of ``q`` from gaitsam's order to the paper's θ1..θ18."""
    return np.asarray(q)[..., PAPER_TO_GAITSAM]


def from_paper_order(theta: np.ndarray) -> np.ndarray:
    """Reorder the last axis of ``theta`` from the paper's θ1..θ18 to gaitsam's order."""
    return np.asarray(theta)[..., GAITSAM_TO_PAPER]


# --------------------------------------------------------------------------- sign maps
# OpenSim Gait2392 signs vs. clinical signs.  Clinical here is the Conventional Gait
# Model / Plug-in-Gait convention that GDI and normative data use: pelvis anterior
# tilt +, obliquity up +, rotation forward (internal) +; hip flexion +, adduction +,
# internal rotation +; knee flexion +; ankle dorsiflexion +; ankle inversion +.
#
# With R0 = (X forward, Y up, Z right) the Gait2392 axes give (right-hand rule):
# - pelvis_tilt about +Z lifts the front of the pelvis: posterior tilt, so clinical = −;
# - hip flexion, ankle dorsiflexion about +Z: clinical = +;
# - knee_angle about +Z moves the shank forward (extension): flexion is negative;
# - hip adduction / rotation and subtalar axes are mirrored on the left, so adduction,
#   internal rotation and inversion are positive on both sides already.
CLINICAL_SIGN: Final[dict[str, float]] = {
    "pelvis_tilt": -1.0,
    "pelvis_list": 1.0,
    "pelvis_rotation": 1.0,
    "pelvis_tx": 1.0,
    "pelvis_ty": 1.0,
    "pelvis_tz": 1.0,
    "hip_flexion_r": 1.0,
    "hip_adduction_r": 1.0,
    "hip_rotation_r": 1.0,
    "knee_angle_r": -1.0,
    "ankle_angle_r": 1.0,
    "subtalar_angle_r": 1.0,
    "hip_flexion_l": 1.0,
    "hip_adduction_l": 1.0,
    "hip_rotation_l": 1.0,
    "knee_angle_l": -1.0,
    "ankle_angle_l": 1.0,
    "subtalar_angle_l": 1.0,
}
"""``clinical = CLINICAL_SIGN[name] * opensim``.  Pelvic obliquity and rotation are
side-dependent in clinical reports: use :func:`clinical_pelvis` for those."""

CLINICAL_SIGN_VECTOR: Final = np.array([CLINICAL_SIGN[n] for n in COORDINATE_NAMES])

CLINICAL_NAMES: Final[dict[str, str]] = {
    "pelvis_tilt": "pelvic tilt (anterior +)",
    "pelvis_list": "pelvic obliquity",
    "pelvis_rotation": "pelvic rotation",
    "pelvis_tx": "pelvis forward",
    "pelvis_ty": "pelvis up",
    "pelvis_tz": "pelvis right",
    "hip_flexion_r": "hip flexion (right)",
    "hip_adduction_r": "hip adduction (right)",
    "hip_rotation_r": "hip internal rotation (right)",
    "knee_angle_r": "knee flexion (right)",
    "ankle_angle_r": "ankle dorsiflexion (right)",
    "subtalar_angle_r": "ankle inversion (right)",
    "hip_flexion_l": "hip flexion (left)",
    "hip_adduction_l": "hip adduction (left)",
    "hip_rotation_l": "hip internal rotation (left)",
    "knee_angle_l": "knee flexion (left)",
    "ankle_angle_l": "ankle dorsiflexion (left)",
    "subtalar_angle_l": "ankle inversion (left)",
}


def opensim_to_clinical(q: np.ndarray) -> np.ndarray:
    """Apply the clinical sign map to the last axis (gaitsam order, any units)."""
    return np.asarray(q) * CLINICAL_SIGN_VECTOR


def clinical_to_opensim(q_clinical: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opensim_to_clinical` (the sign map is its own inverse)."""
    return np.asarray(q_clinical) * CLINICAL_SIGN_VECTOR


def clinical_pelvis(q: np.ndarray, side: str) -> np.ndarray:
    """Pelvic tilt, obliquity and rotation in clinical signs, as reported for ``side``.

    Clinical reports mirror the left side: the pelvis rising on the reported side and
    that side's hip moving forward are positive on both sides.  +list (about +X)
    drops the right hip, and +rotation (about +Y) brings the right hip forward.
    Returns the last axis ``(..., 3)`` in the units of ``q``.
    """
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    q = np.asarray(q)
    tilt = CLINICAL_SIGN["pelvis_tilt"] * q[..., COORDINATE_INDEX["pelvis_tilt"]]
    obliquity = q[..., COORDINATE_INDEX["pelvis_list"]]
    rotation = q[..., COORDINATE_INDEX["pelvis_rotation"]]
    if side == "r":
        return np.stack([tilt, -obliquity, rotation], axis=-1)
    return np.stack([tilt, obliquity, -rotation], axis=-1)


GAIT2392_PELVIS_TO_ISB_TILT_DEG: Final = 2.45
"""Anterior tilt (deg) from the OpenSim Gait2392 pelvis X axis to the ISB / Plug-in-Gait
pelvis (the line from the mid-PSIS (sacral marker) to the mid-ASIS): 2.45° in the
registered ASIS and sacral markers of the scaled Gait2392 ``subject01`` model of the
OpenSim gait example (the model of ``opensim_gait2392_subject01_walk1_ik.mot``), so
PiG tilt = −pelvis_tilt + 2.45°.  Only this part of a
Gait2392 trial's posterior tilt is convention; the rest is the subject's posture."""


# --------------------------------------------------------------------------- mean angles (c1)
THETA_M_PAPER_DEG: Final = np.array([13.0, 8.0, 11.0, 16.0, 1.0, 6.0])
"""θ_M as printed in the paper (Sec. II.C), per leg: hip flexion, hip abduction, hip
rotation, knee flexion, ankle flexion, ankle inversion (deg)."""

# The paper names its θ8 "abduction" and its knee angle "flexion"; OpenSim's
# hip_adduction and knee_angle count the other way.
_PAPER_LEG_SIGN_TO_OPENSIM: Final = np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0])

THETA_M_LEG_RAD: Final = np.deg2rad(THETA_M_PAPER_DEG * _PAPER_LEG_SIGN_TO_OPENSIM)
"""θ_M in OpenSim signs and radians, per leg in :data:`LEG_JOINT_NAMES` order."""

THETA_M: Final = np.concatenate([np.zeros(6), THETA_M_LEG_RAD, THETA_M_LEG_RAD])
"""θ_M as a full 18-vector in gaitsam order (rad, OpenSim signs); pelvis entries unused."""

C1_RELATIVE_VARIANCES: Final = np.array([1.0, 1.0, 1.0, 10.0, 1.0, 10.0])
"""R_θ of EKF-FS (Sec. II.D): c1 measurement variances per leg joint.  A larger
variance is a weaker pull (the knee and subtalar joints move the most)."""

C1_VARIANCES_18: Final = np.concatenate([np.full(6, np.inf), C1_RELATIVE_VARIANCES, C1_RELATIVE_VARIANCES])
"""The c1 variances as an 18-vector in gaitsam order (pelvis: ∞, i.e. no pull)."""

# --------------------------------------------------------------------------- units (VIMU)
UNIT_NAMES: Final[tuple[str, ...]] = ("sacrum", "heel_r", "heel_l")
"""The three VIMUs, in this order everywhere."""
UNIT_SEGMENT: Final[dict[str, str]] = {"sacrum": "pelvis", "heel_r": "foot_r", "heel_l": "foot_l"}

MARKER_ROLES: Final[tuple[str, ...]] = ("central", "left", "right")
"""The bracelet's three ArUco markers (paper Fig. 3)."""

MARKER_SIZE_M: Final = 0.036
"""Printed side of the paper's ArUco markers (3.6 cm)."""

SEGMENT_NAMES: Final[tuple[str, ...]] = (
    "pelvis",
    "femur_r",
    "tibia_r",
    "foot_r",
    "femur_l",
    "tibia_l",
    "foot_l",
)

IMU_RATE_HZ: Final = 100.0
CAMERA_RATE_HZ: Final = 60.0

ACC_UNITS: Final = "m/s^2"
GYRO_UNITS: Final = "rad/s"

# --------------------------------------------------------------------------- unit conversions
RAD2DEG: Final = 180.0 / np.pi
DEG2RAD: Final = np.pi / 180.0
M2CM: Final = 100.0


def coordinates_to_display(q: np.ndarray) -> np.ndarray:
    """Convert the last axis of ``q`` (gaitsam order, SI) to degrees and centimetres."""
    scale = np.array([M2CM if not is_angular(n) else RAD2DEG for n in COORDINATE_NAMES])
    return np.asarray(q) * scale


def coordinates_from_degrees(q_deg: np.ndarray) -> np.ndarray:
    """Convert the last axis from degrees (angles) and metres (translations) to SI.

    This is the `.mot` convention with ``inDegrees=yes``: translations stay in metres.
    """
    scale = np.array([1.0 if not is_angular(n) else DEG2RAD for n in COORDINATE_NAMES])
    return np.asarray(q_deg) * scale


def coordinates_to_degrees(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`coordinates_from_degrees` (angles to degrees, metres kept)."""
    scale = np.array([1.0 if not is_angular(n) else RAD2DEG for n in COORDINATE_NAMES])
    return np.asarray(q) * scale


# --------------------------------------------------------------------------- quaternions
def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Scalar-first (gaitsam) to scalar-last (Pinocchio, SciPy)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Scalar-last (Pinocchio, SciPy) to scalar-first (gaitsam)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)`` (w, x, y, z)."""
    q = np.asarray(q_wxyz, dtype=float)
    flat = q.reshape(-1, 4)
    mats = Rotation.from_quat(quat_wxyz_to_xyzw(flat)).as_matrix()
    return mats.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with w ≥ 0 from rotation matrices ``(..., 3, 3)``."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    q = quat_xyzw_to_wxyz(Rotation.from_matrix(flat).as_quat())
    q = np.where(q[:, :1] < 0.0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def quat_align_sign(q_wxyz: np.ndarray, reference_wxyz: np.ndarray) -> np.ndarray:
    """Return ``±q`` whichever is closer to ``reference`` (both w, x, y, z).

    Quaternions double-cover SO(3); a difference of quaternions is only meaningful
    once the measured sign is chosen closest to the prediction (the paper's EKF).
    """
    q = np.asarray(q_wxyz, dtype=float)
    ref = np.asarray(reference_wxyz, dtype=float)
    dot = np.sum(q * ref, axis=-1, keepdims=True)
    return np.where(dot < 0.0, -q, q)


def pose_matrix(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Homogeneous 4×4 transform(s) from rotation(s) and translation(s)."""
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def pose_from_position_quat(p: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """4×4 transform(s) from position(s) and (w, x, y, z) quaternion(s)."""
    return pose_matrix(quat_to_matrix(q_wxyz), p)


def pose_to_position_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position(s) and (w, x, y, z) quaternion(s) of 4×4 transform(s)."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


# --------------------------------------------------------------------------- twists
def pin_to_gtsam_twist(xi_pin: np.ndarray) -> np.ndarray:
    """Pinocchio ``[v; ω]`` to GTSAM ``[ω; v]`` (last axis of 6, or rows of a 6×n)."""
    xi = np.asarray(xi_pin)
    return np.concatenate([xi[3:6], xi[0:3]], axis=0)


def gtsam_to_pin_twist(xi_gtsam: np.ndarray) -> np.ndarray:
    """GTSAM ``[ω; v]`` to Pinocchio ``[v; ω]`` (first axis of length 6)."""
    xi = np.asarray(xi_gtsam)
    return np.concatenate([xi[3:6], xi[0:3]], axis=0)


PIN_TO_GTSAM_TWIST_PERMUTATION: Final = np.array([3, 4, 5, 0, 1, 2])
"""Row permutation: ``xi_gtsam = xi_pin[PIN_TO_GTSAM_TWIST_PERMUTATION]`` (and the same
permutation maps GTSAM to Pinocchio, as it is its own inverse)."""
