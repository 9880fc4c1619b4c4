"""The EKF's kinematic predictions: the units' poses and IMU signals with their derivatives.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Eq. 1: p = FKM(θ), q = f(R),
Ω = Rᵀ J_R θ̇, a = Rᵀ (J_P θ̈ + J̇_P θ̇) + b_a (gravity subtracted).
:class:`KinematicPredictor` does one Pinocchio pass per step for all units, and gives
the LOCAL Jacobians and IMU predictions with their analytic derivatives (the formulas
of :meth:`LowerLimbModel.imu_measurement_jacobians`, batched over the units).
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
    quat_xyzw_to_wxyz,
)
from gaitsam.model import LowerLimbModel

_LOCAL = pin.ReferenceFrame.LOCAL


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


class KinematicPredictor:
    """Batched Pinocchio evaluation of the units' poses and IMU signals (paper Eq. 1).

    One call does one forward pass for all units that need it.  The IMU formulas are
    those of :meth:`LowerLimbModel.imu_measurement_jacobians` (LOCAL velocity ν, ω and
    spatial acceleration α of the IMU frame; specific force ``α_lin + ω × ν − Rᵀ g``).
    """

    def __init__(self, model: LowerLimbModel) -> None:
        self.model = model
        self._pm, self._pd = model.model, model.data
        self.units = tuple(u for u in UNIT_NAMES if u in model.subject.units)
        self._fid_unit = {u: model.frame_id(u) for u in self.units}
        self._fid_imu = {u: model.frame_id(f"{u}_imu") for u in self.units}
        # The model's own permutations, read through its public converters.
        self._perm = model.jacobian_to_gaitsam(np.arange(N_DOF)[None, :]).ravel().astype(int)
        self._to_pin = model.to_pin(np.arange(N_DOF)).astype(int)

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
        """Poses (and LOCAL Jacobians) of ``pose_units``, IMU predictions of ``imu_units``."""
        pm, pd = self._pm, self._pd
        pose_units, imu_units = list(pose_units), list(imu_units)
        qp = q[self._to_pin]
        if imu_units:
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
        poses: dict[str, UnitKinematics] = {}
        for u in pose_units:
            fid = self._fid_unit[u]
            M = pd.oMf[fid]
            R = M.rotation.copy()
            quat = quat_xyzw_to_wxyz(pin.Quaternion(R).coeffs())
            J = pin.getFrameJacobian(pm, pd, fid, _LOCAL)[:, self._perm] if jacobians else None
            poses[u] = UnitKinematics(R=R, p=M.translation.copy(), quat=quat, J_local=J)
        imus: dict[str, ImuPrediction] = {}
        if not imu_units:
            return poses, imus
        k = len(imu_units)
        lin, ang, alpha, g_local = (np.empty((k, 3)) for _ in range(4))
        for i, u in enumerate(imu_units):
            fid = self._fid_imu[u]
            nu = pin.getFrameVelocity(pm, pd, fid, _LOCAL)
            lin[i], ang[i] = nu.linear, nu.angular
            g_local[i] = pd.oMf[fid].rotation.T @ GRAVITY
            alpha[i] = pin.getFrameAcceleration(pm, pd, fid, _LOCAL).linear
        # Classical acceleration = spatial α_lin + ω × ν (ENGINEERING-NOTES).
        acc = alpha + _cross_rows(ang, lin) - g_local
        if jacobians:
            # Derivatives of all units at once: (k, 6, 18) each, Pinocchio columns.
            d = [pin.getFrameAccelerationDerivatives(pm, pd, self._fid_imu[u], _LOCAL) for u in imu_units]
            v_dq, a_dq, a_dv, a_da = (np.stack([x[j] for x in d]) for j in range(4))
            v_dv = a_da
            S_w, S_v, S_g = _skew_rows(ang), _skew_rows(lin), _skew_rows(g_local)
            blocks = np.empty((k, 15, N_DOF))
            blocks[:, 0:3] = v_dq[:, 3:]
            blocks[:, 3:6] = v_dv[:, 3:]
            blocks[:, 6:9] = a_dq[:, :3] + S_w @ v_dq[:, :3] - S_v @ v_dq[:, 3:] - S_g @ v_dv[:, 3:]
            blocks[:, 9:12] = a_dv[:, :3] + S_w @ v_dv[:, :3] - S_v @ v_dv[:, 3:]
            blocks[:, 12:15] = a_da[:, :3]
            blocks = blocks[:, :, self._perm]  # one permutation to gaitsam's column order
        for i, u in enumerate(imu_units):
            pred = ImuPrediction(gyro=ang[i], acc=acc[i])
            if jacobians:
                b = blocks[i]
                pred.gyro_dq, pred.gyro_dv, pred.acc_dq, pred.acc_dv, pred.acc_da = (
                    b[0:3],
                    b[3:6],
                    b[6:9],
                    b[9:12],
                    b[12:15],
                )
            imus[u] = pred
        return poses, imus


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (k, 3) arrays (``np.cross`` spends most of its time on argument handling)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """The skew-symmetric matrix [v]× of each row of v (k, 3): (k, 3, 3)."""
    x, y, z = v.T
    out = np.zeros((v.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -z, y, -x
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = z, -y, x
    return out
