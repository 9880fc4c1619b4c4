"""`LowerLimbModel`: the paper's 7-segment, 18-DoF lower-limb model in Pinocchio.

Paper Sec. II.A, Fig. 2: a floating pelvis on 3 prismatic and 3 revolute joints,
spherical hips (3 revolute), hinge knees and universal ankles (flexion then
inversion/subtalar, both axes through the ankle centre).  Rotation sequences
follow OpenSim Gait2392: pelvis tilt (Z) – list (X) – rotation (Y), hip
flexion (Z) – adduction (X) – rotation (Y), with the left-side adduction,
rotation and subtalar axes mirrored so that the same sign means the same
clinical motion on both sides (see :mod:`gaitsam.conventions`).

The three prismatic + three revolute base keeps q and v as plain 18-vectors
(a free-flyer would make nq = 19 ≠ nv = 18, docs/engineering-notes.md).

Public API uses gaitsam's coordinate order (:data:`COORDINATE_NAMES`), SI units
and 4×4 numpy poses.  Pinocchio's own q order differs (translations are the
first joints of the chain); the permutation lives here and nowhere else.

Measurement model (paper Eq. 1, gravity explicit):

- gyroscope ``Ω = R_imuᵀ ω`` (the IMU frame's angular velocity, in the IMU frame),
- accelerometer ``f = R_imuᵀ (a_imu − g)``: the specific force of the IMU origin,
  where ``a_imu = J_P q̈ + J̇_P q̇`` is the classical acceleration.

All derivatives come from Pinocchio's analytic algorithms; tests check them
against finite differences.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaitsam.conventions import (
    COORDINATE_INDEX,
    COORDINATE_NAMES,
    GRAVITY,
    MARKER_ROLES,
    N_DOF,
    PIN_TO_GTSAM_TWIST_PERMUTATION,
    SEGMENT_NAMES,
    THETA_M,
    UNIT_NAMES,
)
from gaitsam.io.atomic import atomic_write_text
from gaitsam.subject import Subject

LOCAL = pin.ReferenceFrame.LOCAL
WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

# Segment mass fractions and centre-of-mass positions (Dempster via Winter 2009).
# Inertias matter only for URDF viewing; kinematics never uses them.
_MASS_FRACTION = {"pelvis": 0.142, "femur": 0.100, "tibia": 0.0465, "foot": 0.0145}

KNEE_FLEXION_LIMIT_RAD = np.deg2rad(-5.0)
"""Soft limit on knee_angle (OpenSim sign: flexion negative).  Pelvis and heel poses
admit a hyperextended-knee branch (docs/engineering-notes.md); the inverse geometry keeps the
knee at or below this extension."""


def _axis_joint(axis: np.ndarray) -> pin.JointModel:
    axis = np.asarray(axis, dtype=float)
    for i, joint in enumerate((pin.JointModelRX, pin.JointModelRY, pin.JointModelRZ)):
        e = np.zeros(3)
        e[i] = 1.0
        if np.allclose(axis, e):
            return joint()
    return pin.JointModelRevoluteUnaligned(axis / np.linalg.norm(axis))


def _se3(T: np.ndarray) -> pin.SE3:
    T = np.asarray(T, dtype=float)
    return pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())


def _translation(p) -> pin.SE3:
    return pin.SE3(np.eye(3), np.asarray(p, dtype=float))


@dataclass(frozen=True)
class Visual:
    """One simple shape drawn on a frame of the model (URDF ``<visual>`` semantics).

    Attributes
    ----------
    name : str
        Unique name (``femur_r``, ``heel_r_marker_left``...).
    frame : str
        The model frame it is attached to.
    shape : str
        ``box`` (size = x, y, z lengths), ``cylinder`` (size = radius, length; axis along
        the visual's Z, as URDF has it) or ``sphere`` (size = radius,).
    size : tuple of float
        Metres.
    frame_T_visual : (4, 4) array
        The shape's placement in ``frame``.
    rgba : tuple of float
        Colour, 0–1.
    """

    name: str
    frame: str
    shape: str
    size: tuple[float, ...]
    frame_T_visual: np.ndarray
    rgba: tuple[float, float, float, float]


BONE_RGBA = (0.89, 0.85, 0.79, 1.0)
JOINT_RGBA = (0.35, 0.35, 0.40, 1.0)
UNIT_RGBA = (0.20, 0.45, 0.75, 1.0)
MARKER_RGBA = {"central": (0.05, 0.05, 0.05, 1.0), "left": (0.25, 0.25, 0.25, 1.0), "right": (0.25, 0.25, 0.25, 1.0)}
SIDE_RGBA = {"r": (0.30, 0.50, 0.85, 1.0), "l": (0.85, 0.30, 0.30, 1.0)}
"""Right blue, left red, as in the clinical plots."""


def _cylinder_along_y(length: float) -> np.ndarray:
    """A URDF cylinder (axis Z) turned onto the segment's −Y, from the origin to ``(0, −length, 0)``."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 90.0, degrees=True).as_matrix()  # Z -> -Y
    T[:3, 3] = [0.0, -length / 2.0, 0.0]
    return T


def segment_visuals(subject: Subject) -> list[Visual]:
    """Simple shapes sized from the subject: a box pelvis, cylinder femurs and tibias, box
    feet from heel to toe, spheres at the joint centres, and each unit's bracelet with its
    three markers (printed size) where the calibration puts them.

    The same list feeds the URDF's ``<visual>`` elements and the 3D views, so what a URDF
    viewer shows is what ``gaitsam view`` shows.
    """
    out: list[Visual] = []
    hip_r, hip_l = subject.hip_centre("r"), subject.hip_centre("l")
    width = float(hip_r[2] - hip_l[2]) + 0.10
    pelvis_T = np.eye(4)
    pelvis_T[:3, 3] = [(hip_r[0] + hip_l[0]) / 2.0 + 0.01, (hip_r[1] + hip_l[1]) / 4.0, 0.0]
    out.append(Visual("pelvis", "pelvis", "box", (0.16, 0.12, width), pelvis_T, BONE_RGBA))
    for side in ("r", "l"):
        lf, lt = subject.femur_length(side), subject.tibia_length(side)
        out.append(
            Visual(
                f"femur_{side}", f"femur_{side}", "cylinder", (0.075 * lf, lf), _cylinder_along_y(lf), SIDE_RGBA[side]
            )
        )
        out.append(
            Visual(
                f"tibia_{side}", f"tibia_{side}", "cylinder", (0.06 * lt, lt), _cylinder_along_y(lt), SIDE_RGBA[side]
            )
        )
        heel, toe = subject.heel_point(side), subject.toe_point(side)
        foot_T = np.eye(4)
        foot_T[:3, 3] = (heel + toe) / 2.0
        foot_T[1, 3] = min(heel[1], toe[1]) / 2.0
        length = float(np.linalg.norm((toe - heel)[[0, 2]])) + 0.02
        height = float(-min(heel[1], toe[1])) + 0.01
        out.append(Visual(f"foot_{side}", f"foot_{side}", "box", (length, height, 0.09), foot_T, SIDE_RGBA[side]))
        for joint in ("hip_centre", "knee_centre", "ankle_centre"):
            out.append(Visual(f"{joint}_{side}", f"{joint}_{side}", "sphere", (0.03,), np.eye(4), JOINT_RGBA))
    for unit_name, unit in subject.units.items():
        spread = max(abs(unit.unit_T_left[0, 3]), abs(unit.unit_T_right[0, 3]))
        body_T = np.eye(4)
        body_T[:3, 3] = [0.0, 0.0, -0.012]
        size = (2.0 * spread + unit.marker_size, unit.marker_size, 0.012)
        out.append(Visual(f"{unit_name}_unit", unit_name, "box", size, body_T, UNIT_RGBA))
        for role in MARKER_ROLES:
            frame = LowerLimbModel.unit_frame(unit_name, role)
            face = np.eye(4)
            face[2, 3] = 0.001  # just in front of the bracelet
            out.append(
                Visual(
                    f"{unit_name}_marker_{role}",
                    frame,
                    "box",
                    (unit.marker_size, unit.marker_size, 0.002),
                    face,
                    MARKER_RGBA[role],
                )
            )
    return out


@dataclass(frozen=True)
class ImuJacobians:
    """Derivatives of one unit's IMU prediction (all 3×18, gaitsam column order)."""

    gyro_dq: np.ndarray
    gyro_dv: np.ndarray
    acc_dq: np.ndarray
    acc_dv: np.ndarray
    acc_da: np.ndarray


class LowerLimbModel:
    """Pinocchio model of the lower limbs built from a :class:`Subject`.

    Parameters
    ----------
    subject : Subject, optional
        Skeleton geometry and VIMU placement; the default adult when omitted.

    Attributes
    ----------
    subject : Subject
    model : pinocchio.Model
        The constant model (built once).
    data : pinocchio.Data
        Scratch data reused by every call (allocation costs 60–80 µs).  A model
        object is therefore not thread-safe: use one per thread or process.
    frame_names : tuple of str
        Every named frame: segments, joint centres, landmarks, units, markers, IMUs.

    Notes
    -----
    Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
    Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021, Sec. II.A and Eq. 1.
    """

    def __init__(self, subject: Subject | None = None) -> None:
        self.subject = subject if subject is not None else Subject()
        self.model, self._joint_order = self._build(self.subject)
        self.data = self.model.createData()
        # Pinocchio's q order follows joint creation; map it to gaitsam's order once.
        self._pin_from_gaitsam = np.array([COORDINATE_INDEX[name] for name in self._joint_order])
        self._gaitsam_from_pin = np.argsort(self._pin_from_gaitsam)
        self._frame_ids = {f.name: i for i, f in enumerate(self.model.frames)}
        self.frame_names = tuple(f.name for f in self.model.frames if f.name != "universe")

    # ------------------------------------------------------------------ building
    @staticmethod
    def _build(subject: Subject) -> tuple[pin.Model, list[str]]:
        model = pin.Model()
        model.name = f"gaitsam_lower_limb_{subject.name}"
        order: list[str] = []
        mass = subject.mass

        def add(parent: int, joint: pin.JointModel, placement: pin.SE3, name: str) -> int:
            jid = model.addJoint(parent, joint, placement, name)
            order.append(name)
            return jid

        def body(jid: int, segment: str, length: float, com: np.ndarray) -> None:
            kind = segment.split("_")[0]
            m = _MASS_FRACTION[kind] * mass
            radius = 0.05 if kind != "foot" else 0.03
            inertia = pin.Inertia(
                m,
                np.asarray(com, dtype=float),
                np.diag(
                    [m * (3 * radius**2 + length**2) / 12, m * radius**2 / 2, m * (3 * radius**2 + length**2) / 12]
                ),
            )
            model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())

        def frame(name: str, jid: int, placement: pin.SE3, kind=pin.FrameType.OP_FRAME) -> None:
            parent_frame = model.getFrameId(model.names[jid]) if model.existFrame(model.names[jid]) else 0
            model.addFrame(pin.Frame(name, jid, parent_frame, placement, kind))

        identity = pin.SE3.Identity()
        # Floating base: translations first so that the pelvis pose is T(t) · Rz Rx Ry.
        j = add(0, pin.JointModelPX(), identity, "pelvis_tx")
        j = add(j, pin.JointModelPY(), identity, "pelvis_ty")
        j = add(j, pin.JointModelPZ(), identity, "pelvis_tz")
        j = add(j, pin.JointModelRZ(), identity, "pelvis_tilt")
        j = add(j, pin.JointModelRX(), identity, "pelvis_list")
        pelvis = add(j, pin.JointModelRY(), identity, "pelvis_rotation")
        body(pelvis, "pelvis", 0.2, np.array([-0.07, 0.0, 0.0]))
        frame("pelvis", pelvis, identity, pin.FrameType.BODY)
        frame("mid_asis", pelvis, identity)

        for side in ("r", "l"):
            mirror = 1.0 if side == "r" else -1.0
            hip = subject.hip_centre(side)
            frame(f"hip_centre_{side}", pelvis, _translation(hip))
            j = add(pelvis, pin.JointModelRZ(), _translation(hip), f"hip_flexion_{side}")
            j = add(j, _axis_joint(np.array([mirror, 0.0, 0.0])), identity, f"hip_adduction_{side}")
            femur = add(j, _axis_joint(np.array([0.0, mirror, 0.0])), identity, f"hip_rotation_{side}")
            lf = subject.femur_length(side)
            body(femur, f"femur_{side}", lf, np.array([0.0, -0.433 * lf, 0.0]))
            frame(f"femur_{side}", femur, identity, pin.FrameType.BODY)
            frame(f"knee_centre_{side}", femur, _translation([0.0, -lf, 0.0]))
            tibia = add(femur, pin.JointModelRZ(), _translation([0.0, -lf, 0.0]), f"knee_angle_{side}")
            lt = subject.tibia_length(side)
            body(tibia, f"tibia_{side}", lt, np.array([0.0, -0.433 * lt, 0.0]))
            frame(f"tibia_{side}", tibia, identity, pin.FrameType.BODY)
            frame(f"ankle_centre_{side}", tibia, _translation([0.0, -lt, 0.0]))
            j = add(tibia, pin.JointModelRZ(), _translation([0.0, -lt, 0.0]), f"ankle_angle_{side}")
            foot = add(j, _axis_joint(np.array([mirror, 0.0, 0.0])), identity, f"subtalar_angle_{side}")
            body(foot, f"foot_{side}", 0.2, np.array([0.05, -0.04, 0.0]))
            frame(f"foot_{side}", foot, identity, pin.FrameType.BODY)
            frame(f"heel_{side}_point", foot, _translation(subject.heel_point(side)))
            frame(f"toe_{side}", foot, _translation(subject.toe_point(side)))

        segment_joint = {
            "pelvis": pelvis,
            **{f"foot_{s}": model.getJointId(f"subtalar_angle_{s}") for s in ("r", "l")},
            **{f"femur_{s}": model.getJointId(f"hip_rotation_{s}") for s in ("r", "l")},
            **{f"tibia_{s}": model.getJointId(f"knee_angle_{s}") for s in ("r", "l")},
        }
        for unit_name, unit in subject.units.items():
            jid = segment_joint[unit.segment]
            seg_T_unit = np.asarray(unit.segment_T_unit)
            frame(unit_name, jid, _se3(seg_T_unit))
            frame(f"{unit_name}_imu", jid, _se3(seg_T_unit @ unit.unit_T_imu))
            for role in MARKER_ROLES:
                frame(f"{unit_name}_{role}", jid, _se3(seg_T_unit @ unit.unit_T_marker(role)))
        return model, order

    # ------------------------------------------------------------------ helpers
    def to_pin(self, q: np.ndarray) -> np.ndarray:
        """gaitsam-ordered 18-vector to Pinocchio's q (or v, a) order."""
        return np.asarray(q, dtype=float)[self._pin_from_gaitsam]

    def from_pin(self, q_pin: np.ndarray) -> np.ndarray:
        """Pinocchio-ordered vector to gaitsam's order."""
        return np.asarray(q_pin, dtype=float)[self._gaitsam_from_pin]

    def jacobian_to_gaitsam(self, J_pin: np.ndarray) -> np.ndarray:
        """Reorder the columns of a Jacobian from Pinocchio's to gaitsam's order."""
        return J_pin[:, self._gaitsam_from_pin]

    def frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except KeyError:
            raise KeyError(f"unknown frame {frame!r}; known frames: {', '.join(self.frame_names)}") from None

    @staticmethod
    def unit_frame(unit: str, role: str = "central") -> str:
        """Frame name of a unit's marker (``central`` is the unit frame itself)."""
        return unit if role == "central" else f"{unit}_{role}"

    @staticmethod
    def point_frame(name: str) -> str:
        """Frame name of a landmark point (``heel_r`` is the heel point, not the unit)."""
        return f"{name}_point" if name in ("heel_r", "heel_l") else name

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_DOF,):
            raise ValueError(f"q must be an {N_DOF}-vector in gaitsam order, got shape {q.shape}")
        return q

    def _fk(self, q: np.ndarray) -> None:
        pin.framesForwardKinematics(self.model, self.data, self.to_pin(self._check_q(q)))

    # ------------------------------------------------------------------ poses
    def frame_pose(self, q: np.ndarray, frame: str) -> np.ndarray:
        """World pose (4×4) of a named frame at configuration q."""
        fid = self.frame_id(frame)
        self._fk(q)
        return self.data.oMf[fid].homogeneous.copy()

    def unit_pose(self, q: np.ndarray, unit: str) -> np.ndarray:
        """``w_T_unit``: the unit's (central marker's) world pose."""
        return self.frame_pose(q, unit)

    def unit_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """World pose of every unit at q."""
        self._fk(q)
        return {u: self.data.oMf[self.frame_id(u)].homogeneous.copy() for u in self.subject.units}

    def marker_pose(self, q: np.ndarray, unit: str, role: str) -> np.ndarray:
        """World pose of one bracelet marker."""
        return self.frame_pose(q, self.unit_frame(unit, role))

    def segment_pose(self, q: np.ndarray, segment: str) -> np.ndarray:
        """World pose of a segment frame (``pelvis``, ``femur_r``, ... ``foot_l``)."""
        return self.frame_pose(q, segment)

    def point_position(self, q: np.ndarray, name: str) -> np.ndarray:
        """World position of a landmark (``heel_r``, ``toe_l``, ``knee_centre_r``, ``sacrum``...)."""
        return self.frame_pose(q, self.point_frame(name))[:3, 3]

    def frame_poses_batch(self, Q: np.ndarray, frame: str) -> np.ndarray:
        """World poses (N, 4, 4) of one frame along a trajectory Q (N, 18)."""
        fid = self.frame_id(frame)
        Q = np.asarray(Q, dtype=float)
        out = np.empty((Q.shape[0], 4, 4))
        for k, q in enumerate(Q):
            pin.framesForwardKinematics(self.model, self.data, self.to_pin(q))
            out[k] = self.data.oMf[fid].homogeneous
        return out

    def unit_poses_batch(self, Q: np.ndarray, unit: str) -> np.ndarray:
        """``w_T_unit`` (N, 4, 4) along a trajectory."""
        return self.frame_poses_batch(Q, unit)

    def point_positions_batch(self, Q: np.ndarray, name: str) -> np.ndarray:
        """World positions (N, 3) of a landmark along a trajectory."""
        return self.frame_poses_batch(Q, self.point_frame(name))[:, :3, 3]

    # ------------------------------------------------------------------ Jacobians
    def frame_jacobian(self, q: np.ndarray, frame: str, reference: str = "local") -> np.ndarray:
        """6×18 Jacobian of a frame, Pinocchio row order [v; ω], gaitsam columns.

        ``reference="local"``: body twist, a right perturbation ``T · Exp(J dq)``;
        ``"world_aligned"``: d(world origin position)/dq and world angular velocity.
        """
        fid = self.frame_id(frame)
        rf = LOCAL if reference == "local" else WORLD_ALIGNED
        pin.computeJointJacobians(self.model, self.data, self.to_pin(self._check_q(q)))
        pin.updateFramePlacements(self.model, self.data)
        return self.jacobian_to_gaitsam(pin.getFrameJacobian(self.model, self.data, fid, rf))

    def frame_pose_jacobian(self, q: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose (4×4) and its 6×18 LOCAL Jacobian with GTSAM's ``[ω; v]`` rows.

        This is the Jacobian of ``Pose3.retract``-style right perturbations, ready for
        GTSAM factors: ``T(q + dq) ≈ T(q) · Exp(J dq)``.
        """
        fid = self.frame_id(frame)
        pin.computeJointJacobians(self.model, self.data, self.to_pin(self._check_q(q)))
        pin.updateFramePlacements(self.model, self.data)
        J = pin.getFrameJacobian(self.model, self.data, fid, LOCAL)
        return self.data.oMf[fid].homogeneous.copy(), self.jacobian_to_gaitsam(J[PIN_TO_GTSAM_TWIST_PERMUTATION])

    def unit_jacobians(self, q: np.ndarray, unit: str) -> tuple[np.ndarray, np.ndarray]:
        """The unit's spatial Jacobians of Eq. 1: ``J_P`` (d world position / dq) and
        ``J_R`` (world angular velocity per q̇), each 3×18."""
        J = self.frame_jacobian(q, unit, reference="world_aligned")
        return J[:3].copy(), J[3:].copy()

    # ------------------------------------------------------------------ velocities & accelerations
    def frame_velocity(self, q: np.ndarray, v: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """World linear velocity of the frame origin and world angular velocity."""
        fid = self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, self.to_pin(self._check_q(q)), self.to_pin(v))
        pin.updateFramePlacements(self.model, self.data)
        nu = pin.getFrameVelocity(self.model, self.data, fid, WORLD_ALIGNED)
        return nu.linear.copy(), nu.angular.copy()

    def frame_acceleration(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, frame: str) -> np.ndarray:
        """Classical (not spatial) world acceleration of the frame origin, ``J_P q̈ + J̇_P q̇``."""
        fid = self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, self.to_pin(self._check_q(q)), self.to_pin(v), self.to_pin(a))
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameClassicalAcceleration(self.model, self.data, fid, WORLD_ALIGNED).linear.copy()

    def unit_acceleration(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, unit: str) -> np.ndarray:
        """Classical world acceleration of the unit's IMU origin (Eq. 1, with J̇q̇)."""
        return self.frame_acceleration(q, v, a, f"{unit}_imu")

    def jdot_qdot(self, q: np.ndarray, v: np.ndarray, frame: str) -> np.ndarray:
        """``J̇_P q̇``: the classical acceleration of the frame origin when q̈ = 0."""
        return self.frame_acceleration(q, v, np.zeros(N_DOF), frame)

    def imu_measurements(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, unit: str) -> tuple[np.ndarray, np.ndarray]:
        """Predicted gyroscope (rad/s) and accelerometer specific force (m/s²) of a unit,
        both in its IMU frame (paper Eq. 1, gravity explicit)."""
        fid = self.frame_id(f"{unit}_imu")
        pin.forwardKinematics(self.model, self.data, self.to_pin(self._check_q(q)), self.to_pin(v), self.to_pin(a))
        pin.updateFramePlacements(self.model, self.data)
        gyro = pin.getFrameVelocity(self.model, self.data, fid, LOCAL).angular.copy()
        acc_local = pin.getFrameClassicalAcceleration(self.model, self.data, fid, LOCAL).linear
        R = self.data.oMf[fid].rotation
        return gyro, acc_local - R.T @ GRAVITY

    def imu_measurement_jacobians(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, unit: str) -> ImuJacobians:
        """Analytic derivatives of :meth:`imu_measurements` with respect to q, q̇ and q̈.

        With LOCAL quantities of the IMU frame (linear ``ν``, angular ``ω``, spatial
        acceleration ``α``), the classical acceleration is ``α_lin + ω × ν`` and the
        specific force ``f = α_lin + ω × ν − Rᵀ g``.  A right perturbation
        ``R Exp(δ)`` changes ``Rᵀ g`` by ``[Rᵀ g]× δ`` with ``δ = J_ω dq``.
        """
        fid = self.frame_id(f"{unit}_imu")
        qp, vp, ap = self.to_pin(self._check_q(q)), self.to_pin(v), self.to_pin(a)
        pin.computeForwardKinematicsDerivatives(self.model, self.data, qp, vp, ap)
        pin.updateFramePlacements(self.model, self.data)
        v_dq, a_dq, a_dv, a_da = pin.getFrameAccelerationDerivatives(self.model, self.data, fid, LOCAL)
        v_dv = a_da  # the LOCAL frame Jacobian: ∂ν/∂q̇ = ∂α/∂q̈
        nu = pin.getFrameVelocity(self.model, self.data, fid, LOCAL)
        lin, ang = nu.linear, nu.angular
        R = self.data.oMf[fid].rotation
        S_w, S_v = pin.skew(ang), pin.skew(lin)
        acc_dq = a_dq[:3] + S_w @ v_dq[:3] - S_v @ v_dq[3:] - pin.skew(R.T @ GRAVITY) @ v_dv[3:]
        acc_dv = a_dv[:3] + S_w @ v_dv[:3] - S_v @ v_dv[3:]
        # ∂ω/∂q of the LOCAL velocity is v_dq[3:]; ∂ω/∂q̇ is the angular Jacobian.
        g = self.jacobian_to_gaitsam
        return ImuJacobians(
            gyro_dq=g(v_dq[3:]),
            gyro_dv=g(v_dv[3:]),
            acc_dq=g(acc_dq),
            acc_dv=g(acc_dv),
            acc_da=g(a_da[:3]),
        )

    # ------------------------------------------------------------------ inverse geometry
    def pelvis_from_sacrum(self, w_T_sacrum: np.ndarray) -> np.ndarray:
        """Pelvis coordinates (tilt, list, rotation, tx, ty, tz) from the sacrum unit pose."""
        seg_T_unit = self.subject.units["sacrum"].segment_T_unit
        w_T_pelvis = np.asarray(w_T_sacrum) @ np.linalg.inv(seg_T_unit)
        # Gait2392 pelvis: R = Rz(tilt) · Rx(list) · Ry(rotation), an intrinsic Z-X-Y sequence.
        tilt, lst, rot = Rotation.from_matrix(w_T_pelvis[:3, :3]).as_euler("ZXY")
        return np.array([tilt, lst, rot, *w_T_pelvis[:3, 3]])

    def inverse_geometry(
        self,
        unit_poses: dict[str, np.ndarray],
        q0: np.ndarray | None = None,
        *,
        position_sigma: float = 0.01,
        rotation_sigma: float = np.deg2rad(3.0),
        prior_sigma: float = np.deg2rad(30.0),
    ) -> np.ndarray:
        """q from measured unit poses, by least squares (the paper's x̂_0, Sec. II.D).

        Minimises ``Σ_u ‖Log(Z_u⁻¹ T_u(q))‖²_Σ`` over the units present in
        ``unit_poses``, plus a weak pull of the leg joints towards θ_M (the paper's
        c1, which picks the flexed-knee branch) and a soft knee-extension limit.

        Parameters
        ----------
        unit_poses : dict
            ``unit -> w_T_unit`` (4×4) for any subset of the units.
        q0 : (18,) array, optional
            Starting point; by default the pelvis from the sacrum pose and legs at θ_M.
        """
        if not unit_poses:
            raise ValueError("inverse_geometry needs at least one unit pose")
        unknown = set(unit_poses) - set(self.subject.units)
        if unknown:
            raise ValueError(f"unknown unit(s) {sorted(unknown)}; expected some of {UNIT_NAMES}")
        if q0 is None:
            q0 = THETA_M.copy()
            if "sacrum" in unit_poses:
                q0[:6] = self.pelvis_from_sacrum(unit_poses["sacrum"])
        names = list(unit_poses)
        fids = [self.frame_id(u) for u in names]
        Z_inv = [pin.SE3(np.asarray(unit_poses[u], dtype=float)).inverse() for u in names]
        weights = np.concatenate([np.full(3, 1.0 / position_sigma), np.full(3, 1.0 / rotation_sigma)])
        leg = np.arange(6, N_DOF)
        knees = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])

        def residual_and_jacobian(q: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
            pin.computeJointJacobians(self.model, self.data, self.to_pin(q))
            pin.updateFramePlacements(self.model, self.data)
            res, jac = [], []
            for fid, zi in zip(fids, Z_inv):
                err = zi * self.data.oMf[fid]
                res.append(weights * pin.log6(err).vector)
                J = pin.Jlog6(err) @ pin.getFrameJacobian(self.model, self.data, fid, LOCAL)
                jac.append(weights[:, None] * self.jacobian_to_gaitsam(J))
            prior = np.zeros((leg.size, N_DOF))
            prior[np.arange(leg.size), leg] = 1.0 / sigma
            res.append((q[leg] - THETA_M[leg]) / sigma)
            jac.append(prior)
            # Soft knee limit: penalise extension beyond KNEE_FLEXION_LIMIT_RAD only.
            over = np.maximum(q[knees] - KNEE_FLEXION_LIMIT_RAD, 0.0)
            lim = np.zeros((2, N_DOF))
            lim[np.arange(2), knees] = np.where(over > 0, 1.0 / np.deg2rad(1.0), 0.0)
            res.append(over / np.deg2rad(1.0))
            jac.append(lim)
            return np.concatenate(res), np.vstack(jac)

        def solve(x0: np.ndarray, sigma: float) -> np.ndarray:
            return least_squares(
                lambda q: residual_and_jacobian(q, sigma)[0],
                x0,
                jac=lambda q: residual_and_jacobian(q, sigma)[1],
                method="lm",
                xtol=1e-12,
                ftol=1e-12,
            ).x

        # Two stages: the θ_M pull selects the flexed-knee branch, then a vanishing pull
        # lets the units' poses be met exactly where the leg can reach them (a leg has
        # 6 DoF for the 6 constraints of its heel unit).
        q = solve(np.asarray(q0, dtype=float), prior_sigma)
        return solve(q, 1e3 * prior_sigma)

    # ------------------------------------------------------------------ export
    def describe(self) -> str:
        """A readable table of joints and frames."""
        lines = [f"{self.model.name}: {len(self.model.frames) - 1} frames, nq = nv = {self.model.nq}"]
        lines.append("joints (gaitsam order):")
        for i, name in enumerate(COORDINATE_NAMES):
            jid = self.model.getJointId(name)
            jm = self.model.joints[jid]
            parent = self.model.names[self.model.parents[jid]]
            offset = self.model.jointPlacements[jid].translation
            lines.append(
                f"  {i + 1:2d} {name:18s} {jm.shortname():24s} parent {parent:18s} offset {np.round(offset, 4)}"
            )
        lines.append("frames:")
        for f in self.model.frames[1:]:
            if f.type == pin.FrameType.OP_FRAME:
                lines.append(f"  {f.name:22s} on {self.model.names[f.parentJoint]}")
        return "\n".join(lines)

    def visuals(self) -> list[Visual]:
        """The shapes drawn on this model (:func:`segment_visuals` of its subject)."""
        return segment_visuals(self.subject)

    def segment_of_frame(self, frame: str) -> tuple[str, np.ndarray]:
        """The segment a frame moves with and the frame's fixed placement in it (4×4)."""
        f = self.model.frames[self.frame_id(frame)]
        for segment in SEGMENT_NAMES:
            body = self.model.frames[self.frame_id(segment)]
            if body.parentJoint == f.parentJoint:
                return segment, (body.placement.inverse() * f.placement).homogeneous
        raise KeyError(f"frame {frame!r} is not attached to a segment")

    def write_urdf(self, path: str | Path) -> Path:
        """Write the model as URDF (links per joint, operational frames as fixed links),
        with a ``<visual>`` per shape of :meth:`visuals` so that URDF viewers draw it.

        Pinocchio reads URDF but does not write it, so the file is assembled from the
        Pinocchio model itself; tests load it back with ``pin.buildModelFromUrdf`` and
        compare forward kinematics.
        """
        robot = ET.Element("robot", name=self.model.name)

        def origin(parent: ET.Element, M: pin.SE3) -> None:
            rpy = pin.rpy.matrixToRpy(M.rotation)
            ET.SubElement(
                parent,
                "origin",
                xyz=" ".join(f"{x:.9g}" for x in M.translation),
                rpy=" ".join(f"{x:.9g}" for x in rpy),
            )

        ET.SubElement(robot, "link", name="ground")
        link_of = {0: "ground"}
        for jid in range(1, self.model.njoints):
            name = self.model.names[jid]
            link = f"{name}_link"
            link_of[jid] = link
            el = ET.SubElement(robot, "link", name=link)
            inertia = self.model.inertias[jid]
            if inertia.mass > 0:
                inertial = ET.SubElement(el, "inertial")
                origin(inertial, pin.SE3(np.eye(3), inertia.lever))
                ET.SubElement(inertial, "mass", value=f"{inertia.mass:.9g}")
                I = inertia.inertia
                ET.SubElement(
                    inertial,
                    "inertia",
                    ixx=f"{I[0, 0]:.9g}",
                    ixy=f"{I[0, 1]:.9g}",
                    ixz=f"{I[0, 2]:.9g}",
                    iyy=f"{I[1, 1]:.9g}",
                    iyz=f"{I[1, 2]:.9g}",
                    izz=f"{I[2, 2]:.9g}",
                )
            jm = self.model.joints[jid]
            short = jm.shortname()
            prismatic = short.startswith("JointModelP")
            joint = ET.SubElement(robot, "joint", name=name, type="prismatic" if prismatic else "revolute")
            origin(joint, self.model.jointPlacements[jid])
            ET.SubElement(joint, "parent", link=link_of[self.model.parents[jid]])
            ET.SubElement(joint, "child", link=link)
            axis = {"X": (1, 0, 0), "Y": (0, 1, 0), "Z": (0, 0, 1)}.get(short[-1])
            if axis is None:
                axis = tuple(jm.extract().axis)
            ET.SubElement(joint, "axis", xyz=" ".join(f"{x:.9g}" for x in axis))
            limit = (-5.0, 5.0) if prismatic else (-np.pi, np.pi)
            ET.SubElement(joint, "limit", lower=f"{limit[0]}", upper=f"{limit[1]}", effort="1000", velocity="100")
        link_elements = {el.get("name"): el for el in robot.iter("link")}
        for f in self.model.frames[1:]:
            if f.type != pin.FrameType.OP_FRAME:
                continue
            link_elements[f.name] = ET.SubElement(robot, "link", name=f.name)
            joint = ET.SubElement(robot, "joint", name=f"{f.name}_fixed", type="fixed")
            origin(joint, f.placement)
            ET.SubElement(joint, "parent", link=link_of[f.parentJoint])
            ET.SubElement(joint, "child", link=f.name)
        for v in self.visuals():
            f = self.model.frames[self.frame_id(v.frame)]
            if f.type == pin.FrameType.OP_FRAME:
                link, placement = f.name, pin.SE3.Identity()
            else:  # a segment (BODY) frame: its joint's link
                link, placement = link_of[f.parentJoint], f.placement
            visual = ET.SubElement(link_elements[link], "visual", name=v.name)
            origin(visual, placement * _se3(v.frame_T_visual))
            geometry = ET.SubElement(visual, "geometry")
            if v.shape == "box":
                ET.SubElement(geometry, "box", size=" ".join(f"{x:.9g}" for x in v.size))
            elif v.shape == "cylinder":
                ET.SubElement(geometry, "cylinder", radius=f"{v.size[0]:.9g}", length=f"{v.size[1]:.9g}")
            else:
                ET.SubElement(geometry, "sphere", radius=f"{v.size[0]:.9g}")
            material = ET.SubElement(visual, "material", name=f"{v.name}_colour")
            ET.SubElement(material, "color", rgba=" ".join(f"{x:.3g}" for x in v.rgba))
        ET.indent(robot)
        return atomic_write_text(path, '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n")
