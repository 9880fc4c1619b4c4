"""The EKF's measurement model: the rows of Eq. 3 with their analytic Jacobians.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.A, II.C.

- :class:`KinematicPredictor`: one Pinocchio pass per step for the units' poses,
  LOCAL Jacobians and IMU predictions with their analytic derivatives (the
  formulas of :meth:`LowerLimbModel.imu_measurement_jacobians`, batched over the
  units so that the forward-kinematics derivatives are computed once per step).
- :func:`build_rows`: the rows of Eq. 3 for the measurements available at one
  step — p and q of each seen central marker, a and Ω of each IMU sample, c1 and
  c2 — with their variances, innovations and Jacobians w.r.t. (q, q̇, q̈, b_a).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from gaitsam.conventions import (
    COORDINATE_INDEX,
    GRAVITY,
    LEG_INDICES,
    N_DOF,
    THETA_M,
    UNIT_NAMES,
    quat_xyzw_to_wxyz,
)
from gaitsam.estimators.ekf_common import N_BIAS
from gaitsam.model import LowerLimbModel

# Row kinds, for diagnostics.
KIND_P, KIND_Q, KIND_ACC, KIND_GYRO, KIND_C1, KIND_C2, KIND_KNEE = range(7)
KIND_NAMES = ("p", "q", "acc", "gyro", "c1", "c2", "knee_limit")
KNEE_INDICES = (COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"])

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
        for u in imu_units:
            fid = self._fid_imu[u]
            nu = pin.getFrameVelocity(pm, pd, fid, _LOCAL)
            lin, ang = nu.linear, nu.angular
            R = pd.oMf[fid].rotation
            g_local = R.T @ GRAVITY
            # Classical acceleration = spatial α_lin + ω × ν (ENGINEERING-NOTES).
            alpha = pin.getFrameAcceleration(pm, pd, fid, _LOCAL).linear
            acc = alpha + np.cross(ang, lin) - g_local
            pred = ImuPrediction(gyro=ang.copy(), acc=acc)
            if jacobians:
                v_dq, a_dq, a_dv, a_da = pin.getFrameAccelerationDerivatives(pm, pd, fid, _LOCAL)
                v_dv = a_da
                S_w, S_v = pin.skew(ang), pin.skew(lin)
                p = self._perm
                pred.gyro_dq = v_dq[3:][:, p]
                pred.gyro_dv = v_dv[3:][:, p]
                pred.acc_dq = (a_dq[:3] + S_w @ v_dq[:3] - S_v @ v_dq[3:] - pin.skew(g_local) @ v_dv[3:])[:, p]
                pred.acc_dv = (a_dv[:3] + S_w @ v_dv[:3] - S_v @ v_dv[3:])[:, p]
                pred.acc_da = a_da[:3][:, p]
            imus[u] = pred
        return poses, imus


# ============================================================================ quaternion algebra
def quat_left(q: np.ndarray) -> np.ndarray:
    """``L(q)`` with ``q ⊗ p = L(q) p`` (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def quat_right(q: np.ndarray) -> np.ndarray:
    """``R(q)`` with ``p ⊗ q = R(q) p`` (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def align_sign(q: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``±q``, whichever is closer to ``reference`` (PAPER.md: sign resolved against the prediction)."""
    return -q if float(q @ reference) < 0.0 else q


# ============================================================================ measurement rows
@dataclass
class MarkerMeasurement:
    """One observed (or held) marker pose in R0, from one camera."""

    unit: str
    role: str
    position: np.ndarray
    quaternion: np.ndarray  # (w, x, y, z)
    held: bool = False
    alt_position: np.ndarray | None = None  # the other solution of the planar pose (IPPE)
    alt_quaternion: np.ndarray | None = None


@dataclass
class Rows:
    """Stacked measurement rows of one step (paper Eq. 3) with their Jacobians.

    ``H_q, H_v, H_a`` are m×18 (w.r.t. q, q̇, q̈) and ``H_b`` m×9 (w.r.t. b_a);
    ``innovation = y − h`` (Eq. 8) and ``variance`` is the diagonal of R.
    """

    innovation: np.ndarray
    variance: np.ndarray
    H_q: np.ndarray
    H_v: np.ndarray | None
    H_a: np.ndarray | None
    H_b: np.ndarray | None
    kind: np.ndarray
    unit: np.ndarray
    group: np.ndarray  # marker measurement index of each row (−1: not a marker row)

    def __len__(self) -> int:
        return self.innovation.size

    def select(self, keep: np.ndarray) -> Rows:
        def sub(a):
            return None if a is None else a[keep]

        return Rows(
            self.innovation[keep],
            self.variance[keep],
            self.H_q[keep],
            sub(self.H_v),
            sub(self.H_a),
            sub(self.H_b),
            self.kind[keep],
            self.unit[keep],
            self.group[keep],
        )


@dataclass
class RowVariances:
    """Diagonal R entries per row kind (paper's R_p, R_q, R_a, R_Ω, R_θ, c2)."""

    p: float
    q: float
    acc: float
    gyro: float
    theta_legs: np.ndarray  # (12,) for joints 7..18
    c2: float
    occluded: float


class _RowBuilder:
    def __init__(self) -> None:
        self.innov: list[np.ndarray] = []
        self.var: list[np.ndarray] = []
        self.Hq: list[np.ndarray] = []
        self.Hv: list[tuple[int, np.ndarray]] = []
        self.Ha: list[tuple[int, np.ndarray]] = []
        self.Hb: list[tuple[int, np.ndarray]] = []
        self.kind: list[np.ndarray] = []
        self.unit: list[np.ndarray] = []
        self.group: list[np.ndarray] = []
        self.m = 0

    def add(self, innov, var, Hq, kind, unit_index, Hv=None, Ha=None, Hb=None, group=-1) -> None:
        n = innov.size
        self.group.append(np.full(n, group))
        self.innov.append(innov)
        self.var.append(np.broadcast_to(np.asarray(var, dtype=float), (n,)))
        self.Hq.append(Hq)
        if Hv is not None:
            self.Hv.append((self.m, Hv))
        if Ha is not None:
            self.Ha.append((self.m, Ha))
        if Hb is not None:
            self.Hb.append((self.m, Hb))
        self.kind.append(np.full(n, kind))
        self.unit.append(np.full(n, unit_index))
        self.m += n

    def build(self) -> Rows:
        m = self.m

        def dense(blocks: list[tuple[int, np.ndarray]], width: int) -> np.ndarray | None:
            if not blocks:
                return None
            out = np.zeros((m, width))
            for start, block in blocks:
                out[start : start + block.shape[0]] = block
            return out

        return Rows(
            innovation=np.concatenate(self.innov) if m else np.zeros(0),
            variance=np.concatenate(self.var) if m else np.zeros(0),
            H_q=np.vstack(self.Hq) if m else np.zeros((0, N_DOF)),
            H_v=dense(self.Hv, N_DOF),
            H_a=dense(self.Ha, N_DOF),
            H_b=dense(self.Hb, N_BIAS),
            kind=np.concatenate(self.kind) if m else np.zeros(0, dtype=int),
            unit=np.concatenate(self.unit) if m else np.zeros(0, dtype=int),
            group=np.concatenate(self.group) if m else np.zeros(0, dtype=int),
        )


def build_rows(
    predictor: KinematicPredictor,
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    bias: np.ndarray,
    *,
    markers: list[MarkerMeasurement],
    imu: list[tuple[str, np.ndarray, np.ndarray]],
    with_c1: bool,
    variances: RowVariances,
    bracelet: dict[str, dict[str, np.ndarray]],
    constraint_form: str = "squared",
    knee_limit: tuple[float, float] | None = None,
    jacobians: bool = True,
) -> Rows:
    """Measurement rows of Eq. 3 for one step.

    Parameters
    ----------
    markers : list of MarkerMeasurement
        Central markers give p (3 rows) and q (4 rows) of their unit; side markers give
        the unit's c2 rows (7 per marker).  PAPER.md's reading of c2: the side marker's
        measured pose expressed in the FK-predicted central frame,
        ``r_l^v(θ) = R_v(θ)ᵀ (r_l,measured − p_v(θ))``, against its calibrated value.
    imu : list of (unit, acc, gyro)
        One IMU sample per entry: a (3 rows, with the unit's b_a) and Ω (3 rows).
    with_c1 : bool
        Add the c1 rows of joints 7..18 (mean-angle pull towards θ_M).
    bracelet : dict
        ``bracelet[unit][role] = (r_c (3,), q_c (4,))`` calibrated side-marker pose in
        the central frame, as ``np.concatenate``-d 7-vectors.
    knee_limit : (limit_rad, variance) or None
        Soft one-sided knee-extension limit rows (an extension, see EkfCommonConfig).
    """
    units = predictor.units
    pose_units = sorted({m.unit for m in markers}, key=units.index)
    imu_units = sorted({s[0] for s in imu}, key=units.index)
    poses, imus = predictor.evaluate(q, v, a, pose_units, imu_units, jacobians=jacobians)
    rb = _RowBuilder()
    squared = constraint_form == "squared"
    zeros3 = np.zeros((3, N_DOF))
    for gi, mk in enumerate(markers):
        k = poses[mk.unit]
        ui = units.index(mk.unit)
        J = k.J_local
        if mk.alt_quaternion is not None:
            mk = _closest_solution(mk, k, bracelet)
        if mk.role == "central":
            var_p = variances.occluded if mk.held else variances.p
            var_q = variances.occluded if mk.held else variances.q
            # p = FK(θ): d p_world = R · J_v,local dθ
            Hp = k.R @ J[:3] if jacobians else zeros3
            rb.add(mk.position - k.p, var_p, Hp, KIND_P, ui, group=gi)
            # q = f(R): q(θ + dθ) = q ⊗ [1, ½ J_ω dθ]; measured sign aligned to the prediction.
            y_q = align_sign(mk.quaternion, k.quat)
            Hqq = 0.5 * quat_left(k.quat)[:, 1:] @ J[3:] if jacobians else np.zeros((4, N_DOF))
            rb.add(y_q - k.quat, var_q, Hqq, KIND_Q, ui, group=gi)
        else:
            var = variances.occluded if mk.held else variances.c2
            # c2 (PAPER.md reading): side marker in the predicted central frame.
            r_rel = k.R.T @ (mk.position - k.p)
            q_rel = _quat_mul(quat_conj(k.quat), mk.quaternion)
            ref = bracelet[mk.unit][mk.role]
            q_rel = align_sign(q_rel, ref[3:])
            h = np.concatenate([r_rel, q_rel])
            if jacobians:
                # R_v → R_v Exp(δ), δ = J_ω dθ:  d r = [r]× δ − J_v,local dθ;
                # q_rel → [1, −δ/2] ⊗ q_rel:  d q = −½ R(q_rel)[:, 1:] δ.
                Hr = pin.skew(r_rel) @ J[3:] - J[:3]
                Hqr = -0.5 * quat_right(q_rel)[:, 1:] @ J[3:]
                Hc = np.vstack([Hr, Hqr])
            else:
                Hc = np.zeros((7, N_DOF))
            d = h - ref
            if squared:
                rb.add(-(d**2), var, 2.0 * d[:, None] * Hc, KIND_C2, ui, group=gi)
            else:
                rb.add(-d, var, Hc, KIND_C2, ui, group=gi)
    for unit, acc, gyro in imu:
        pred = imus[unit]
        ui = units.index(unit)
        b = bias[3 * ui : 3 * ui + 3]
        Hb = np.zeros((3, N_BIAS))
        Hb[:, 3 * ui : 3 * ui + 3] = np.eye(3)
        if jacobians:
            rb.add(acc - pred.acc - b, variances.acc, pred.acc_dq, KIND_ACC, ui, Hv=pred.acc_dv, Ha=pred.acc_da, Hb=Hb)
            rb.add(gyro - pred.gyro, variances.gyro, pred.gyro_dq, KIND_GYRO, ui, Hv=pred.gyro_dv)
        else:
            rb.add(acc - pred.acc - b, variances.acc, zeros3, KIND_ACC, ui)
            rb.add(gyro - pred.gyro, variances.gyro, zeros3, KIND_GYRO, ui)
    if with_c1:
        d = q[LEG_INDICES] - THETA_M[LEG_INDICES]
        H = np.zeros((LEG_INDICES.size, N_DOF))
        H[np.arange(LEG_INDICES.size), LEG_INDICES] = 2.0 * d if squared else 1.0
        rb.add(-(d**2) if squared else -d, variances.theta_legs, H, KIND_C1, -1)
    if knee_limit is not None:
        limit, var = knee_limit
        for j in KNEE_INDICES:
            if q[j] > limit:
                H = np.zeros((1, N_DOF))
                H[0, j] = 1.0
                rb.add(np.array([limit - q[j]]), var, H, KIND_KNEE, -1)
    return rb.build()


def _closest_solution(mk: MarkerMeasurement, k: UnitKinematics, bracelet: dict) -> MarkerMeasurement:
    """The marker's pose solution (primary or IPPE alternative) closest in orientation to the prediction."""
    if mk.role == "central":
        predicted = k.quat
    else:
        predicted = _quat_mul(k.quat, bracelet[mk.unit][mk.role][3:])
    if abs(float(mk.alt_quaternion @ predicted)) > abs(float(mk.quaternion @ predicted)):
        return MarkerMeasurement(mk.unit, mk.role, mk.alt_position, mk.alt_quaternion, mk.held)
    return mk


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return quat_left(a) @ b
