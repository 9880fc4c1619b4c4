"""True sensor kinematics: unit and marker poses, and the ideal IMU signals.

Each unit rides on its segment through ``seg_T_unit · D(t) · unit_T_imu``, where
``D(t) = [R_δ(t), d(t)]`` is the soft-tissue artefact (:mod:`gaitsam.sim.sta`,
identity when it is off).  With the segment's world rotation ``R_s``, body angular
velocity ``ω`` and acceleration ``α`` (Pinocchio LOCAL), and the classical world
acceleration ``a_s`` of its origin, the IMU at ``r(t)`` in the segment frame has

    ω_imu = R_siᵀ ω + vee(R_siᵀ Ṙ_si)
    p̈_imu = a_s + R_s (α × r + ω × (ω × r) + 2 ω × ṙ + r̈)
    f     = (R_s R_si)ᵀ (p̈_imu − g)

(the rigid-body acceleration transport of a point moving in a moving frame).
Without artefact this is exactly paper Eq. 1 and equals
:meth:`gaitsam.model.LowerLimbModel.imu_measurements`; the tests check both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from gaitsam.conventions import GRAVITY, MARKER_ROLES
from gaitsam.model import LowerLimbModel
from gaitsam.sim.sta import UnitArtefact, euler_xyz_with_derivatives

LOCAL = pin.ReferenceFrame.LOCAL
WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass
class UnitTruth:
    """True kinematics of one unit at a set of times.

    Attributes
    ----------
    w_T_unit : (N, 4, 4) array
        Central marker (unit) pose in R0, artefact included.
    gyro : (N, 3) array
        True angular rate of the IMU frame, in the IMU frame (rad/s).
    specific_force : (N, 3) array
        True specific force at the IMU origin, in the IMU frame (m/s²).
    w_T_imu : (N, 4, 4) array
    w_v_imu : (N, 3) array
        World velocity of the IMU origin (m/s).
    """

    w_T_unit: np.ndarray
    gyro: np.ndarray
    specific_force: np.ndarray
    w_T_imu: np.ndarray
    w_v_imu: np.ndarray


def _segment_motion(model: LowerLimbModel, Q: np.ndarray, V: np.ndarray, A: np.ndarray, segment: str):
    """World pose, body ω and α, world velocity and classical acceleration of a segment origin."""
    fid = model.frame_id(segment)
    n = Q.shape[0]
    T = np.empty((n, 4, 4))
    w = np.empty((n, 3))
    alpha = np.empty((n, 3))
    vel = np.empty((n, 3))
    acc = np.empty((n, 3))
    m, d = model.model, model.data
    for k in range(n):
        pin.forwardKinematics(m, d, model.to_pin(Q[k]), model.to_pin(V[k]), model.to_pin(A[k]))
        pin.updateFramePlacements(m, d)
        T[k] = d.oMf[fid].homogeneous
        nu = pin.getFrameVelocity(m, d, fid, LOCAL)
        w[k] = nu.angular
        alpha[k] = pin.getFrameAcceleration(m, d, fid, LOCAL).angular
        vel[k] = T[k, :3, :3] @ nu.linear
        acc[k] = pin.getFrameClassicalAcceleration(m, d, fid, WORLD_ALIGNED).linear
    return T, w, alpha, vel, acc


def unit_truth(
    model: LowerLimbModel,
    unit: str,
    t: np.ndarray,
    Q: np.ndarray,
    V: np.ndarray,
    A: np.ndarray,
    artefact: UnitArtefact | None = None,
) -> UnitTruth:
    """True pose and IMU signals of ``unit`` along ``(Q, V, A)`` at times ``t``."""
    placement = model.subject.units[unit]
    T_s, w, alpha, vel_s, acc_s = _segment_motion(model, Q, V, A, placement.segment)
    n = Q.shape[0]
    R_su, p_su = placement.segment_T_unit[:3, :3], placement.segment_T_unit[:3, 3]
    R_ui, p_ui = placement.unit_T_imu[:3, :3], placement.unit_T_imu[:3, 3]
    if artefact is None:
        R_d = np.broadcast_to(np.eye(3), (n, 3, 3))
        Rd_d = Rdd_d = np.zeros((n, 3, 3))
        d0 = d1 = d2 = np.zeros((n, 3))
    else:
        delta, delta_d, delta_dd = artefact.evaluate(t, Q, V, A)
        R_d, Rd_d, Rdd_d = euler_xyz_with_derivatives(delta[:, :3], delta_d[:, :3], delta_dd[:, :3])
        d0, d1, d2 = delta[:, 3:], delta_d[:, 3:], delta_dd[:, 3:]
    # IMU in the segment frame and its derivatives.
    R_si = R_su @ R_d @ R_ui
    Rd_si = R_su @ Rd_d @ R_ui
    r = p_su + (d0 + np.einsum("nij,j->ni", R_d, p_ui)) @ R_su.T
    r_d = (d1 + np.einsum("nij,j->ni", Rd_d, p_ui)) @ R_su.T
    r_dd = (d2 + np.einsum("nij,j->ni", Rdd_d, p_ui)) @ R_su.T
    Omega = np.einsum("nji,njk->nik", R_si, Rd_si)
    w_rel = np.stack([Omega[:, 2, 1], Omega[:, 0, 2], Omega[:, 1, 0]], axis=1)
    gyro = np.einsum("nji,nj->ni", R_si, w) + w_rel
    R_s = T_s[:, :3, :3]
    local = np.cross(alpha, r) + np.cross(w, np.cross(w, r)) + 2.0 * np.cross(w, r_d) + r_dd
    acc_imu = acc_s + np.einsum("nij,nj->ni", R_s, local)
    R_i = R_s @ R_si
    specific_force = np.einsum("nji,nj->ni", R_i, acc_imu - GRAVITY)
    w_T_imu = np.zeros((n, 4, 4))
    w_T_imu[:, :3, :3] = R_i
    w_T_imu[:, :3, 3] = T_s[:, :3, 3] + np.einsum("nij,nj->ni", R_s, r)
    w_T_imu[:, 3, 3] = 1.0
    w_v_imu = vel_s + np.einsum("nij,nj->ni", R_s, np.cross(w, r) + r_d)
    # Unit (central marker) pose: seg_T_unit · D.
    D = np.zeros((n, 4, 4))
    D[:, :3, :3] = R_d
    D[:, :3, 3] = d0
    D[:, 3, 3] = 1.0
    w_T_unit = T_s @ placement.segment_T_unit @ D
    return UnitTruth(w_T_unit=w_T_unit, gyro=gyro, specific_force=specific_force, w_T_imu=w_T_imu, w_v_imu=w_v_imu)


def segment_poses(model: LowerLimbModel, Q: np.ndarray, segments: tuple[str, ...]) -> dict[str, np.ndarray]:
    """World poses (N, 4, 4) of several segments with one forward-kinematics pass per sample."""
    ids = {seg: model.frame_id(seg) for seg in segments}
    out = {seg: np.empty((Q.shape[0], 4, 4)) for seg in segments}
    for k, q in enumerate(np.asarray(Q, dtype=float)):
        pin.framesForwardKinematics(model.model, model.data, model.to_pin(q))
        for seg, fid in ids.items():
            out[seg][k] = model.data.oMf[fid].homogeneous
    return out


def unit_poses(
    model: LowerLimbModel,
    unit: str,
    t: np.ndarray,
    Q: np.ndarray,
    artefact: UnitArtefact | None = None,
    V: np.ndarray | None = None,
    A: np.ndarray | None = None,
    *,
    w_T_segment: np.ndarray | None = None,
) -> np.ndarray:
    """``w_T_unit`` (N, 4, 4) with the artefact (which needs q only for its value).

    ``w_T_segment`` may pass the segment poses already computed (:func:`segment_poses`).
    """
    placement = model.subject.units[unit]
    T_s = model.frame_poses_batch(Q, placement.segment) if w_T_segment is None else w_T_segment
    n = Q.shape[0]
    D = np.tile(np.eye(4), (n, 1, 1))
    if artefact is not None:
        zeros = np.zeros_like(Q)
        delta, _, _ = artefact.evaluate(t, Q, zeros if V is None else V, zeros if A is None else A)
        D[:, :3, :3] = euler_xyz_with_derivatives(delta[:, :3], np.zeros((n, 3)), np.zeros((n, 3)))[0]
        D[:, :3, 3] = delta[:, 3:]
    return T_s @ placement.segment_T_unit @ D


def marker_poses(model: LowerLimbModel, unit: str, w_T_unit: np.ndarray) -> dict[str, np.ndarray]:
    """World poses (N, 4, 4) of the unit's three markers from its central pose."""
    placement = model.subject.units[unit]
    return {role: w_T_unit @ placement.unit_T_marker(role) for role in MARKER_ROLES}
