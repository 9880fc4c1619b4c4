"""The EKF's kinematic predictions: the units' poses and IMU signals with their derivatives.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Eq. 1: p = FKM(θ), q = f(R),
Ω = Rᵀ J_R θ̇, a = Rᵀ (J_P θ̈ + J̇_P θ̇) + b_a (gravity subtracted).
:class:`KinematicPredictor` does one Pinocchio pass per step for all units, and gives
the LOCAL Jacobians and IMU predictions with their analytic derivatives (the formulas
of :meth:`LowerLimbModel.imu_measurement_jacobians`, batched over the units; the
arithmetic after Pinocchio's calls is compiled, :mod:`gaitsam.estimators.ekf_kernels`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from gaitsam.conventions import (
    GRAVITY,
    N_DOF,
    UNIT_NAMES,
)
from gaitsam.estimators.ekf_kernels import imu_kinematics, unit_kinematics
from gaitsam.model import LowerLimbModel

_LOCAL = pin.ReferenceFrame.LOCAL
_GRAVITY = np.ascontiguousarray(GRAVITY, dtype=float)


# ============================================================================ kinematics
@dataclass
class UnitKinematics:
    """FK of one unit's central marker frame: pose and LOCAL Jacobian (Pinocchio rows [v; ω])."""

    R: np.ndarray
    p: np.ndarray
    quat: np.ndarray  # (w, x, y, z), sign as Pinocchio returns it
    J_local: np.ndarray | None  # 6×18, gaitsam columns


@dataclass
class ImuPrediction:
    """One unit's predicted gyro and specific force, with derivatives (3×18 each)."""

    gyro: np.ndarray
    acc: np.ndarray
    gyro_dq: np.ndarray | None = None
    gyro_dv: np.ndarray | None = None
    acc_dq: np.ndarray | None = None
    acc_dv: np.ndarray | None = None
    acc_da: np.ndarray | None = None


@dataclass
class UnitArrays:
    """FK of every unit at once, stacked in :attr:`KinematicPredictor.units` order.

    Attributes
    ----------
    R, p, quat : (U, 3, 3), (U, 3), (U, 4)
        Central-marker frame pose (quaternion (w, x, y, z), sign as Pinocchio returns it).
    J_local : (U, 6, 18) or None
        LOCAL Jacobians (Pinocchio rows [v; ω], gaitsam columns).
    gyro, acc : (U, 3) or None
        Predicted gyroscope and specific force (without b_a), when the IMUs were evaluated.
    imu_jacobian : (U, 6, 54) or None
        Rows [a (3); Ω (3)], columns (q, q̇, q̈), gaitsam order.
    """

    R: np.ndarray
    p: np.ndarray
    quat: np.ndarray
    J_local: np.ndarray | None = None
    gyro: np.ndarray | None = None
    acc: np.ndarray | None = None
    imu_jacobian: np.ndarray | None = None


class KinematicPredictor:
    """Batched Pinocchio evaluation of the units' poses and IMU signals (paper Eq. 1).

    One call does one forward pass for all units.  The IMU formulas are those of
    :meth:`LowerLimbModel.imu_measurement_jacobians` (LOCAL velocity ν, ω and spatial
    acceleration α of the IMU frame; specific force ``α_lin + ω × ν − Rᵀ g``).
    """

    def __init__(self, model: LowerLimbModel) -> None:
        self.model = model
        self._pm, self._pd = model.model, model.data
        self.units = tuple(u for u in UNIT_NAMES if u in model.subject.units)
        self._fid_unit = [model.frame_id(u) for u in self.units]
        self._fid_imu = [model.frame_id(f"{u}_imu") for u in self.units]
        # The model's own permutations, read through its public converters.
        self._perm = model.jacobian_to_gaitsam(np.arange(N_DOF)[None, :]).ravel().astype(int)
        self._perm3 = np.concatenate([self._perm, self._perm + N_DOF, self._perm + 2 * N_DOF])
        self._to_pin = model.to_pin(np.arange(N_DOF)).astype(int)

    def evaluate_units(
        self, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, imu: bool = True, jacobians: bool = True
    ) -> UnitArrays:
        """Poses (and LOCAL Jacobians) of every unit, and their IMU predictions when ``imu``."""
        pm, pd = self._pm, self._pd
        qp = q[self._to_pin]
        if imu:
            vp, ap = v[self._to_pin], a[self._to_pin]
            if jacobians:
                # Fills placements, velocities, accelerations, data.J and the derivative terms.
                pin.computeForwardKinematicsDerivatives(pm, pd, qp, vp, ap)
            else:
                pin.forwardKinematics(pm, pd, qp, vp, ap)
        elif jacobians:
            pin.computeJointJacobians(pm, pd, qp)
        else:
            pin.forwardKinematics(pm, pd, qp)
        pin.updateFramePlacements(pm, pd)
        k = len(self.units)
        oMf = pd.oMf
        R = np.empty((k, 3, 3))
        p = np.empty((k, 3))
        J = np.empty((k, 6, N_DOF))
        for i, f in enumerate(self._fid_unit):
            M = oMf[f]
            R[i], p[i] = M.rotation, M.translation
            if jacobians:
                J[i] = pin.getFrameJacobian(pm, pd, f, _LOCAL)
        # The quaternions (Eigen's algorithm, Pinocchio's sign) and J in gaitsam's columns, compiled.
        quat = np.empty((k, 4))
        J_local = np.empty((k, 6, N_DOF))
        unit_kinematics(R, J, self._perm, quat, J_local)
        out = UnitArrays(R=R, p=p, quat=quat, J_local=J_local if jacobians else None)
        if not imu:
            return out
        lin = np.empty((k, 3))
        ang = np.empty((k, 3))
        alpha = np.empty((k, 3))
        R_imu = np.empty((k, 3, 3))
        # (U, 4, 6, 18): v_dq, a_dq, a_dv, a_da of every IMU frame, Pinocchio columns; v_dv = a_da.
        d = np.zeros((k, 4, 6, N_DOF))
        for i, f in enumerate(self._fid_imu):
            nu = pin.getFrameVelocity(pm, pd, f, _LOCAL)
            lin[i], ang[i] = nu.linear, nu.angular
            alpha[i] = pin.getFrameAcceleration(pm, pd, f, _LOCAL).linear
            R_imu[i] = oMf[f].rotation
            if jacobians:
                d[i, 0], d[i, 1], d[i, 2], d[i, 3] = pin.getFrameAccelerationDerivatives(pm, pd, f, _LOCAL)
        # Classical acceleration = spatial α_lin + ω × ν − Rᵀ g (docs/engineering-notes.md), and its
        # derivatives, compiled (ekf_kernels.imu_kinematics); the Jacobian in gaitsam's column order.
        out.acc = np.empty((k, 3))
        out.gyro = ang
        jac = np.empty((k, 6, 3 * N_DOF))
        imu_kinematics(R_imu, lin, ang, alpha, d, _GRAVITY, self._perm3, out.acc, jac)
        if jacobians:
            out.imu_jacobian = jac
        return out

    def evaluate(
        self,
        q: np.ndarray,
        v: np.ndarray,
        a: np.ndarray,
        pose_units: Iterable[str],
        imu_units: Iterable[str],
        *,
        jacobians: bool = True,
    ) -> tuple[dict[str, UnitKinematics], dict[str, ImuPrediction]]:
        """Poses (and LOCAL Jacobians) of ``pose_units``, IMU predictions of ``imu_units``, by name."""
        pose_units, imu_units = list(pose_units), list(imu_units)
        k = self.evaluate_units(q, v, a, imu=bool(imu_units), jacobians=jacobians)
        poses = {}
        for u in pose_units:
            i = self.units.index(u)
            J = None if k.J_local is None else k.J_local[i]
            poses[u] = UnitKinematics(R=k.R[i], p=k.p[i], quat=k.quat[i], J_local=J)
        imus = {}
        for u in imu_units:
            i = self.units.index(u)
            pred = ImuPrediction(gyro=k.gyro[i], acc=k.acc[i])
            if jacobians:
                jac = k.imu_jacobian[i]
                pred.acc_dq, pred.acc_dv, pred.acc_da = (
                    jac[:3, :N_DOF],
                    jac[:3, N_DOF : 2 * N_DOF],
                    jac[:3, 2 * N_DOF :],
                )
                pred.gyro_dq, pred.gyro_dv = jac[3:, :N_DOF], jac[3:, N_DOF : 2 * N_DOF]
            imus[u] = pred
        return poses, imus


_SKEW_INDEX = np.array([[3, 2, 1], [2, 3, 0], [1, 0, 3]])  # into (x, y, z, 0)
_SKEW_SIGN = np.array([[1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, 1.0, 1.0]])


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """The skew-symmetric matrix [v]× of each row of v (k, 3): (k, 3, 3), as a signed gather."""
    ext = np.zeros((v.shape[0], 4))
    ext[:, :3] = v
    return ext[:, _SKEW_INDEX] * _SKEW_SIGN
