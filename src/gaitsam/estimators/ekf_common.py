"""What EKF-CA and EKF-FS share: the measurement model, the update and the stepping.

Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021, Sec. II.C–D.  Both filters
predict the same measurement vector (Eq. 3) from joint coordinates q, velocities
q̇, accelerations q̈ and the accelerometer bias b_a; they differ only in how the
state maps to (q, q̇, q̈) and in the process model.  This module holds:

- :class:`KinematicPredictor`: one Pinocchio pass per step for the units' poses,
  LOCAL Jacobians and IMU predictions with their analytic derivatives (the
  formulas of :meth:`LowerLimbModel.imu_measurement_jacobians`, batched over the
  units so that the forward-kinematics derivatives are computed once per step).
- :func:`build_rows`: the rows of Eq. 3 for the measurements available at one
  step — p and q of each seen central marker, a and Ω of each IMU sample, c1 and
  c2 — with their variances, innovations and Jacobians w.r.t. (q, q̇, q̈, b_a).
- :func:`kalman_update`: Eq. 8, Joseph form (or the cheaper standard form).
- :class:`EkfEstimator` / :class:`OnlineEkf`: the stepping over a session's
  asynchronous streams, shared by both filters.

Stepping (how the filter meets asynchronous streams)
----------------------------------------------------
``stepping = "event"`` (default): the filter predicts to the time of each
measurement with that interval's own dt and updates with the rows of the
measurements stamped at that time only (an IMU sample of a unit: its a and Ω
rows; a camera frame: the p, q and c2 rows of the markers it saw, plus the c1
rows once per camera time).  Nothing is resampled and no sample is dropped: IMU
samples at 100 Hz and camera frames at 60 Hz keep their own clocks (DESIGN.md).

``stepping = "camera"``: the paper's own scheme (Sec. III.A: the C++ reader
sampled all VIMU data synchronously at 60 Hz): one step per camera time, with the
latest IMU sample of each unit (each sample used once, so a second camera a few
ms later does not count it again).  It drops 40 % of the IMU samples and is
offered to reproduce the paper and for speed.

The paper's Q is a per-step covariance at its 60 Hz step T_s.  With irregular
steps, Q is scaled by ``dt / reference_step_s`` so that the process noise per unit
of time is the paper's whatever the step rate (a random walk's variance grows
linearly with time).  c1 is applied once per camera time, i.e. at the paper's rate.

Conventions: rows and Jacobian columns follow gaitsam's coordinate order;
quaternions are (w, x, y, z) (:mod:`gaitsam.conventions`); the IMU bias b_a of
unit ``u`` occupies ``3·UNIT_NAMES.index(u)`` .. ``+3`` of the 9-vector (paper: one
9-vector for the three units).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.stats
from threadpoolctl import threadpool_limits

from gaitsam.conventions import (
    COORDINATE_INDEX,
    GRAVITY,
    LEG_INDICES,
    MARKER_ROLES,
    N_DOF,
    THETA_M,
    UNIT_NAMES,
    quat_xyzw_to_wxyz,
)
from gaitsam.estimators.base import ConfigError, Estimate, Estimator, OnlineEstimator, check_positive
from gaitsam.model import LowerLimbModel
from gaitsam.trajectory import Trajectory

N_BIAS = 3 * len(UNIT_NAMES)
"""Length of the accelerometer bias b_a (paper Eq. 5: one 9-vector for 3 units)."""

PAPER_STEP_S = 1.0 / 60.0
"""The paper's sampling time T_s (60 Hz synchronous reading, Sec. III.A)."""

# Row kinds, for diagnostics.
KIND_P, KIND_Q, KIND_ACC, KIND_GYRO, KIND_C1, KIND_C2, KIND_KNEE = range(7)
KIND_NAMES = ("p", "q", "acc", "gyro", "c1", "c2", "knee_limit")
KNEE_INDICES = (COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"])

_LOCAL = pin.ReferenceFrame.LOCAL


# ============================================================================ config
@dataclass
class EkfCommonConfig:
    """Settings both EKFs share (the paper's, unless marked as an extension).

    Attributes
    ----------
    r_c2 : float
        Variance of the rigid-bracelet constraint rows c2 (paper: 1e-3, "the reference
        values are almost exact").
    p0 : float
        Initial error covariance P_0 = p0 · I (paper: I).
    occlusion : {"hold", "drop"}
        ``"hold"`` (paper Sec. II.D): when a camera frame sees none of a unit's three
        markers, the unit's marker rows repeat their previous values with variance
        ``r_occluded``.  ``"drop"``: such rows are simply left out (the better option:
        a held value is a wrong measurement, only weakly trusted).
    r_occluded : float
        Variance of held rows (paper: 1e3).
    constraint_form : {"squared", "linear"}
        ``"squared"`` (paper Eq. 3): h_c1 = (θ − θ_M)², h_c2 = (r − r_c)², y = 0.
        ``"linear"`` (extension): h = θ resp. r with y = θ_M resp. r_c; the same
        optimum, but the Jacobian does not vanish at it.
    update_form : {"joseph", "standard"}
        Covariance update of Eq. 8 (Joseph, the paper's) or ``(I − KH)P`` (half the cost).
    stepping : {"event", "camera"}
        See the module notes.
    reference_step_s : float
        The step at which Q is a per-step covariance (the paper's T_s = 1/60 s).
    track_residuals : bool
        Record posterior tracking residuals of p, q, a and Ω per unit (paper Fig. 6);
        the tuning turns it off for speed.
    blas_threads : int
        BLAS threads during estimation; 1 is fastest for EKF-sized matrices
        (ENGINEERING-NOTES).
    knee_extension_limit_deg : float or None
        Extension (not in the paper; None = off): a one-sided soft limit on each knee's
        extension (OpenSim knee_angle, flexion negative), a row ``y = limit, h = θ_knee``
        active only beyond it.  Pelvis and heel poses admit a hyperextended-knee branch
        that the squared c1 pull cannot always undo (ENGINEERING-NOTES).
    knee_limit_std_deg : float
        Standard deviation of that row (deg).
    apply_clock_offset : bool
        Offline, shift IMU times by the session's ``imu_to_camera_offset`` (when known) so
        that both streams share the camera clock.  The online form takes times as pushed.
    resolve_flips : bool
        Ours, on by default (the paper is silent on the planar-pose ambiguity): when a marker row carries the second solution of
        its planar pose problem (IPPE ``alt_*``), use whichever solution's orientation is
        closer to the prediction (DESIGN.md: an ArUco flip is resolved against the
        prediction).
    marker_gate_probability : float or None
        Extension (not in the paper; None = off): reject a marker measurement (its 7 p/q
        or c2 rows) whose Mahalanobis distance ``νᵀ S⁻¹ ν`` exceeds the χ²(7) quantile of
        this probability (e.g. 0.999).
    """

    r_c2: float = 1e-3
    p0: float = 1.0
    occlusion: str = "hold"
    r_occluded: float = 1e3
    constraint_form: str = "squared"
    update_form: str = "joseph"
    stepping: str = "event"
    reference_step_s: float = PAPER_STEP_S
    track_residuals: bool = True
    blas_threads: int = 1
    knee_extension_limit_deg: float | None = None
    knee_limit_std_deg: float = 1.0
    apply_clock_offset: bool = True
    resolve_flips: bool = True
    marker_gate_probability: float | None = None

    def _check_common(self) -> None:
        self.r_c2 = float(check_positive("r_c2", self.r_c2))
        self.p0 = float(check_positive("p0", self.p0))
        self.r_occluded = float(check_positive("r_occluded", self.r_occluded))
        self.reference_step_s = float(check_positive("reference_step_s", self.reference_step_s))
        _check_choice("occlusion", self.occlusion, ("hold", "drop"))
        _check_choice("constraint_form", self.constraint_form, ("squared", "linear"))
        _check_choice("update_form", self.update_form, ("joseph", "standard"))
        _check_choice("stepping", self.stepping, ("event", "camera"))
        if not isinstance(self.track_residuals, bool):
            raise ConfigError(f"track_residuals must be true or false, got {self.track_residuals!r}")
        if self.knee_extension_limit_deg is not None:
            self.knee_extension_limit_deg = float(self.knee_extension_limit_deg)
            if not np.isfinite(self.knee_extension_limit_deg):
                raise ConfigError(f"knee_extension_limit_deg must be finite, got {self.knee_extension_limit_deg!r}")
        self.knee_limit_std_deg = float(check_positive("knee_limit_std_deg", self.knee_limit_std_deg))
        if self.marker_gate_probability is not None:
            self.marker_gate_probability = float(self.marker_gate_probability)
            if not 0.0 < self.marker_gate_probability < 1.0:
                raise ConfigError(
                    f"marker_gate_probability must be in (0, 1) (e.g. 0.999) or omitted, got {self.marker_gate_probability}"
                )
        if not isinstance(self.resolve_flips, bool):
            raise ConfigError(f"resolve_flips must be true or false, got {self.resolve_flips!r}")
        if not isinstance(self.apply_clock_offset, bool):
            raise ConfigError(f"apply_clock_offset must be true or false, got {self.apply_clock_offset!r}")
        if not isinstance(self.blas_threads, int) or self.blas_threads < 1:
            raise ConfigError(f"blas_threads must be an integer ≥ 1, got {self.blas_threads!r}")


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {list(choices)}, got {value!r}")


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Angles wrapped to [−π, π)."""
    return (theta + np.pi) % (2.0 * np.pi) - np.pi


def leg_variances(r_theta: np.ndarray) -> np.ndarray:
    """The c1 variances of joints 7..18 (12) from the six per-leg values (left/right symmetric)."""
    return np.concatenate([r_theta, r_theta])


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


# ============================================================================ update (Eq. 8)
@dataclass
class UpdateResult:
    nis: float
    dof: int
    ok: bool


def kalman_update(
    x: np.ndarray, P: np.ndarray, H: np.ndarray, innovation: np.ndarray, variance: np.ndarray, *, joseph: bool = True
) -> UpdateResult:
    """EKF update of Eq. 8 in place: S = HPHᵀ + R, K = PHᵀS⁻¹, x += Kν, and the Joseph form
    ``P = KRKᵀ + (I − KH) P (I − KH)ᵀ`` (or ``(I − KH) P`` when ``joseph=False``).

    Returns the normalised innovation squared ``νᵀ S⁻¹ ν`` (NIS) and its degrees of freedom.
    A numerically non-positive S leaves the state unchanged (``ok=False``).
    """
    PHt = P @ H.T
    S = H @ PHt
    S[np.diag_indices_from(S)] += variance
    try:
        cho = scipy.linalg.cho_factor(S, lower=True, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return UpdateResult(nis=float("nan"), dof=innovation.size, ok=False)
    K = scipy.linalg.cho_solve(cho, PHt.T, check_finite=False).T
    Sinv_nu = scipy.linalg.cho_solve(cho, innovation, check_finite=False)
    x += K @ innovation
    KPHt = K @ PHt.T  # K H P  (n×n from n×m · m×n)
    if joseph:
        # Eq. 8's Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ, expanded to
        # P − KHP − (KHP)ᵀ + K S Kᵀ: the same matrix for any K, in O(n²m) instead of O(n³).
        P += (K @ S) @ K.T - KPHt - KPHt.T
    else:
        P -= KPHt
    P[:] = 0.5 * (P + P.T)
    return UpdateResult(nis=float(innovation @ Sinv_nu), dof=innovation.size, ok=True)


# ============================================================================ process models
class ProcessModel(ABC):
    """How a filter's state maps to (q, q̇, q̈, b_a) and evolves (Eq. 4–7)."""

    n: int

    @abstractmethod
    def initial_state(self, q0: np.ndarray, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """x̂_0 and P_0 from the inverse-geometry q0 at time t0."""

    @abstractmethod
    def predict(self, x: np.ndarray, P: np.ndarray, dt: float) -> None:
        """Eq. 4 in place for an interval dt ≥ 0."""

    @abstractmethod
    def joint_state(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈, b_a) at time t."""

    @abstractmethod
    def state_jacobian(self, rows: Rows, x: np.ndarray, t: float) -> np.ndarray:
        """H = ∂h/∂x (m×n) from the rows' derivatives w.r.t. q, q̇, q̈ and b_a."""

    @abstractmethod
    def q_covariance(self, x: np.ndarray, P: np.ndarray, t: float) -> np.ndarray:
        """Marginal covariance of q (18×18) at t."""

    @abstractmethod
    def normalise(self, x: np.ndarray) -> None:
        """Wrap what is an angle modulo 2π in place (a pose cannot tell θ from θ + 2π)."""


# ============================================================================ stepping
@dataclass
class StepLog:
    """Per-step diagnostics (one entry per filter step)."""

    t: list[float] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    dof: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    camera: list[bool] = field(default_factory=list)
    innovation_rms: list[np.ndarray] = field(default_factory=list)  # per row kind, prior, before gating


class EkfRun:
    """The filter's state machine: initialise, then predict/update per step.

    Shared by :meth:`EkfEstimator.estimate` (steps grouped by timestamp) and
    :class:`OnlineEkf` (one step per pushed measurement).
    """

    def __init__(self, estimator: EkfEstimator, subject) -> None:
        self.est = estimator
        self.cfg = estimator.config
        self.model = LowerLimbModel(subject)
        self.predictor = KinematicPredictor(self.model)
        self.units = self.predictor.units
        self.process = estimator.make_process_model()
        self.variances = estimator.row_variances()
        p_gate = self.cfg.marker_gate_probability
        self.gate = None if p_gate is None else float(scipy.stats.chi2.ppf(p_gate, 7))
        self.n_gated = 0
        limit = self.cfg.knee_extension_limit_deg
        self.knee_limit = None if limit is None else (np.deg2rad(limit), np.deg2rad(self.cfg.knee_limit_std_deg) ** 2)
        self.bracelet = {
            u: {
                role: np.concatenate(
                    [
                        subject.units[u].unit_T_marker(role)[:3, 3],
                        quat_xyzw_to_wxyz(pin.Quaternion(subject.units[u].unit_T_marker(role)[:3, :3]).coeffs()),
                    ]
                )
                for role in MARKER_ROLES
                if role != "central"
            }
            for u in self.units
        }
        self._side_T_unit = {
            (u, role): np.linalg.inv(subject.units[u].unit_T_marker(role)) for u in self.units for role in MARKER_ROLES
        }
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self.t0: float | None = None
        self._last_c1_t: float | None = None
        self._last_markers: dict[str, list[MarkerMeasurement]] = {}
        self._latest_imu: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.log = StepLog()
        # Outputs at camera times.
        self.out_t: list[float] = []
        self.out_q: list[np.ndarray] = []
        self.out_v: list[np.ndarray] = []
        self.out_a: list[np.ndarray] = []
        self.out_cov: list[np.ndarray] = []
        self.residuals: dict[str, list] = {}

    # ------------------------------------------------------------------ helpers
    def _measurements_of(self, frames: list) -> list[MarkerMeasurement]:
        out = []
        for frame in frames:
            obs = frame.observations
            for i in range(len(obs)):
                unit, role = str(obs.unit[i]), str(obs.role[i])
                if unit not in self.units or role not in MARKER_ROLES:
                    continue
                m = MarkerMeasurement(unit, role, obs.position[i].copy(), obs.quaternion[i].copy())
                if self.cfg.resolve_flips and np.all(np.isfinite(obs.alt_quaternion[i])):
                    m.alt_position = obs.alt_position[i].copy()
                    m.alt_quaternion = obs.alt_quaternion[i].copy()
                out.append(m)
        return out

    def unit_pose_from_marker(self, m: MarkerMeasurement) -> np.ndarray:
        """``w_T_unit`` implied by one marker observation (through the bracelet calibration)."""
        T = np.eye(4)
        T[:3, :3] = pin.Quaternion(m.quaternion[0], *m.quaternion[1:]).toRotationMatrix()
        T[:3, 3] = m.position
        return T @ self._side_T_unit[(m.unit, m.role)]

    def initialise(self, t: float, frames: list) -> bool:
        """x̂_0 from inverse geometry on the first frame(s) that see a unit (Sec. II.D)."""
        measurements = self._measurements_of(frames)
        if not measurements:
            return False
        poses: dict[str, np.ndarray] = {}
        for role in MARKER_ROLES:  # central markers first, side markers stand in
            for m in measurements:
                if m.role == role and m.unit not in poses:
                    poses[m.unit] = self.unit_pose_from_marker(m)
        q0 = self.model.inverse_geometry(poses)
        self.x, self.P = self.process.initial_state(q0, t)
        self.t = self.t0 = t
        return True

    @property
    def initialised(self) -> bool:
        return self.x is not None

    # ------------------------------------------------------------------ one step
    def step(self, t: float, imu_samples: list, frames: list) -> None:
        """Predict to t, then update with the rows of ``imu_samples`` and ``frames``."""
        wall = time.perf_counter()
        if t < self.t - 1e-12:
            raise ValueError(f"measurement at t = {t:.6f} s arrived after t = {self.t:.6f} s; push in time order")
        cfg = self.cfg
        self.process.predict(self.x, self.P, max(t - self.t, 0.0))
        self.t = max(t, self.t)
        markers = self._measurements_of(frames)
        if frames:
            seen = {m.unit for m in markers}
            for u in self.units:
                if u in seen:
                    self._last_markers[u] = [m for m in markers if m.unit == u]
                elif cfg.occlusion == "hold" and u in self._last_markers:
                    # Paper Sec. II.D: all three markers lost → previous values, R = 1e3.
                    for m in self._last_markers[u]:
                        markers.append(MarkerMeasurement(m.unit, m.role, m.position, m.quaternion, held=True))
        with_c1 = bool(frames) and (self._last_c1_t is None or t > self._last_c1_t)
        if with_c1:
            self._last_c1_t = t
        imu = [(s.unit, s.acc, s.gyro) for s in imu_samples if s.unit in self.units]
        q, v, a, b = self.process.joint_state(self.x, self.t)
        rows = build_rows(
            self.predictor,
            q,
            v,
            a,
            b,
            markers=markers,
            imu=imu,
            with_c1=with_c1,
            variances=self.variances,
            bracelet=self.bracelet,
            constraint_form=cfg.constraint_form,
            knee_limit=self.knee_limit,
        )
        nis, dof = float("nan"), 0
        innov = np.full(len(KIND_NAMES), np.nan)
        for kind in np.unique(rows.kind):
            innov[kind] = np.sqrt(np.mean(rows.innovation[rows.kind == kind] ** 2))
        self.log.innovation_rms.append(innov)
        if len(rows) and self.gate is not None:
            rows = self._gated(rows)
        if len(rows):
            H = self.process.state_jacobian(rows, self.x, self.t)
            res = kalman_update(self.x, self.P, H, rows.innovation, rows.variance, joseph=cfg.update_form == "joseph")
            nis, dof = res.nis, res.dof
            self.process.normalise(self.x)
        self.log.t.append(self.t)
        self.log.nis.append(nis)
        self.log.dof.append(dof)
        self.log.camera.append(bool(frames))
        if cfg.track_residuals:
            self._track(markers, imu)
        self.log.seconds.append(time.perf_counter() - wall)
        if frames:
            self._output()

    def _gated(self, rows: Rows) -> Rows:
        """Drop marker measurements whose Mahalanobis distance exceeds the χ² gate."""
        H = self.process.state_jacobian(rows, self.x, self.t)
        S = H @ self.P @ H.T
        S[np.diag_indices_from(S)] += rows.variance
        keep = np.ones(len(rows), dtype=bool)
        for g in np.unique(rows.group[rows.group >= 0]):
            idx = np.flatnonzero(rows.group == g)
            nu = rows.innovation[idx]
            try:
                d2 = float(nu @ np.linalg.solve(S[np.ix_(idx, idx)], nu))
            except np.linalg.LinAlgError:
                continue
            if d2 > self.gate:
                keep[idx] = False
        self.n_gated += int(np.count_nonzero(~keep))
        return rows if keep.all() else rows.select(keep)

    def _track(self, markers: list[MarkerMeasurement], imu: list) -> None:
        """Posterior tracking residuals (measured − predicted) per unit: paper Fig. 6."""
        q, v, a, b = self.process.joint_state(self.x, self.t)
        central = [m for m in markers if m.role == "central" and not m.held]
        imu_units = [s[0] for s in imu]
        poses, imus = self.predictor.evaluate(q, v, a, [m.unit for m in central], imu_units, jacobians=False)
        for m in central:
            k = poses[m.unit]
            self.residuals.setdefault(f"residual_p_{m.unit}", []).append((self.t, *(m.position - k.p)))
            dq = align_sign(m.quaternion, k.quat) - k.quat
            self.residuals.setdefault(f"residual_q_{m.unit}", []).append((self.t, *dq))
        for unit, acc, gyro in imu:
            ui = self.units.index(unit)
            pred = imus[unit]
            r_acc = acc - pred.acc - b[3 * ui : 3 * ui + 3]
            self.residuals.setdefault(f"residual_acc_{unit}", []).append((self.t, *r_acc))
            self.residuals.setdefault(f"residual_gyro_{unit}", []).append((self.t, *(gyro - pred.gyro)))

    def _output(self) -> None:
        q, v, a, _ = self.process.joint_state(self.x, self.t)
        if self.out_t and self.out_t[-1] == self.t:
            self.out_q[-1], self.out_v[-1], self.out_a[-1] = q, v, a
            self.out_cov[-1] = self.process.q_covariance(self.x, self.P, self.t)
            return
        self.out_t.append(self.t)
        self.out_q.append(q)
        self.out_v.append(v)
        self.out_a.append(a)
        self.out_cov.append(self.process.q_covariance(self.x, self.P, self.t))

    def diverged(self) -> bool:
        return not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(np.diagonal(self.P))))

    # ------------------------------------------------------------------ result
    def trajectory(self, method: str) -> Trajectory:
        if not self.out_t:
            raise ValueError("the filter produced no estimate: no camera frame saw any unit")
        seconds = np.asarray(self.log.seconds)
        span = self.out_t[-1] - self.out_t[0] if len(self.out_t) > 1 else 0.0
        diagnostics: dict[str, Any] = {
            "step_t": np.asarray(self.log.t),
            "nis": np.asarray(self.log.nis),
            "nis_dof": np.asarray(self.log.dof),
            "step_seconds": seconds,
            "step_is_camera": np.asarray(self.log.camera),
            "innovation_rms_by_kind": np.asarray(self.log.innovation_rms).reshape(-1, len(KIND_NAMES)),
            "innovation_kinds": list(KIND_NAMES),
            "n_steps": int(seconds.size),
            "step_time_median_ms": float(np.median(seconds) * 1e3) if seconds.size else float("nan"),
            "step_time_p95_ms": float(np.percentile(seconds, 95) * 1e3) if seconds.size else float("nan"),
            "filter_seconds": float(seconds.sum()),
            "real_time_factor": float(span / seconds.sum()) if seconds.sum() > 0 else float("nan"),
            "stepping": self.cfg.stepping,
            "occlusion": self.cfg.occlusion,
            "state_dimension": int(self.process.n),
            "gated_rows": int(self.n_gated),
        }
        for key, rows in self.residuals.items():
            arr = np.asarray(rows, dtype=float)
            diagnostics[key] = arr
            diagnostics[f"{key}_rms"] = float(np.sqrt(np.mean(np.sum(arr[:, 1:] ** 2, axis=1))))
        diagnostics.update(self.est.extra_diagnostics(self))
        return Trajectory(
            t=np.asarray(self.out_t),
            q=np.asarray(self.out_q),
            v=np.asarray(self.out_v),
            a=np.asarray(self.out_a),
            q_cov=np.asarray(self.out_cov),
            method=method,
            diagnostics=diagnostics,
        )


def grouped_by_time(items: Iterable) -> Iterator[tuple[float, list, list]]:
    """Consecutive measurements sharing one timestamp: ``(t, imu_samples, camera_frames)``."""
    t_cur, imu, frames = None, [], []
    for item in items:
        t = float(item.t)
        if t_cur is not None and t != t_cur:
            yield t_cur, imu, frames
            imu, frames = [], []
        t_cur = t
        (frames if hasattr(item, "observations") else imu).append(item)
    if t_cur is not None:
        yield t_cur, imu, frames


Monitor = Callable[[float, np.ndarray], bool]
"""Called with (t, q) at each output; returning True stops the run (tuning's early stop)."""


class EkfEstimator(Estimator):
    """Offline and online EKF over a session (shared by EKF-CA and EKF-FS)."""

    config: Any

    @abstractmethod
    def make_process_model(self) -> ProcessModel: ...

    @abstractmethod
    def row_variances(self) -> RowVariances: ...

    def extra_diagnostics(self, run: EkfRun) -> dict:
        return {}

    def prepare(self, session) -> None:
        """Hook to look at the session's streams before filtering (e.g. EKF-FS's ω_0)."""

    def estimate(self, session, *, monitor: Monitor | None = None) -> Trajectory:
        """Filter the whole trial; returns the estimates at the camera frame times.

        ``monitor(t, q)`` is called at each camera time and may stop the run early by
        returning True (used by the tuning); the trajectory then ends there and
        ``diagnostics["stopped_early"]`` is True.
        """
        self.prepare(session)
        run = EkfRun(self, session.subject)
        stopped = False
        with threadpool_limits(limits=self.config.blas_threads, user_api="blas"):
            for t, imu, frames in grouped_by_time(self._stream(session)):
                if self.config.stepping == "camera":
                    for s in imu:
                        run._latest_imu[s.unit] = s
                    if not frames:
                        continue
                    # Each held sample is used once: two cameras a few ms apart must not
                    # count the same IMU sample twice.
                    imu = list(run._latest_imu.values())
                    run._latest_imu.clear()
                if not run.initialised:
                    if not frames or not run.initialise(t, frames):
                        continue
                run.step(t, imu, frames)
                if run.diverged():
                    stopped = True
                    break
                if monitor is not None and frames and monitor(run.t, run.out_q[-1]):
                    stopped = True
                    break
        traj = run.trajectory(self.name or type(self).__name__.lower())
        traj.diagnostics["stopped_early"] = stopped
        traj.diagnostics["diverged"] = run.diverged()
        return traj

    def _stream(self, session) -> Iterator:
        offset = session.imu_to_camera_offset if self.config.apply_clock_offset else None
        if not offset:
            yield from session.measurement_stream()
            return
        # IMU times on the camera clock (Session.imu_to_camera_offset), merged again in time order.
        from gaitsam.session import ImuSample

        items = []
        for item in session.measurement_stream():
            if hasattr(item, "observations"):
                items.append((item.t, 1, item))
            else:
                items.append((item.t + offset, 0, ImuSample(item.t + offset, item.unit, item.acc, item.gyro)))
        items.sort(key=lambda x: (x[0], x[1]))
        for _, _, item in items:
            yield item

    def online(self, session) -> OnlineEkf:
        """Streaming form for the subject of ``session``: push measurements in time order."""
        self.prepare(session)
        return OnlineEkf(self, session.subject)


class OnlineEkf(OnlineEstimator):
    """Streaming EKF: ``push(ImuSample | CameraFrame) -> Estimate | None``.

    Each push is one filter step (``stepping="event"``): predict to the
    measurement's time, update with its rows.  With ``stepping="camera"``, IMU
    samples are held and the step happens at the next camera frame.  Nothing is
    returned before the first camera frame that sees a unit (x̂_0 needs it).
    """

    def __init__(self, estimator: EkfEstimator, subject) -> None:
        self.run = EkfRun(estimator, subject)
        self.name = estimator.name or type(estimator).__name__.lower()
        self._limits = threadpool_limits(limits=estimator.config.blas_threads, user_api="blas")

    def push(self, measurement) -> Estimate | None:
        wall = time.perf_counter()
        run = self.run
        is_frame = hasattr(measurement, "observations")
        imu, frames = ([], [measurement]) if is_frame else ([measurement], [])
        if run.cfg.stepping == "camera":
            if not is_frame:
                run._latest_imu[measurement.unit] = measurement
                return None
            imu = list(run._latest_imu.values())
            run._latest_imu.clear()
        if not run.initialised:
            if not is_frame or not run.initialise(float(measurement.t), frames):
                return None
        run.step(float(measurement.t), imu, frames)
        q, v, _, _ = run.process.joint_state(run.x, run.t)
        cov = run.process.q_covariance(run.x, run.P, run.t)
        return Estimate(
            t=run.t,
            q=q,
            v=v,
            q_std=np.sqrt(np.clip(np.diag(cov), 0.0, None)),
            latency_s=time.perf_counter() - wall,
        )

    def finish(self) -> Trajectory:
        self._limits.restore_original_limits()
        return self.run.trajectory(self.name)
