"""The EKF's measurement model: the rows of Eq. 3 with their analytic Jacobians.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.A, II.C.

- the predictions come from :class:`gaitsam.estimators.ekf_kinematics.KinematicPredictor`;
- :func:`build_rows`: the rows of Eq. 3 for the measurements available at one
  step — p and q of each seen central marker, a and Ω of each IMU sample, c1 and
  c2 — with their variances, innovations and Jacobians w.r.t. (q, q̇, q̈, b_a);
- :func:`compress_marker_rows`: each unit's marker rows replaced by the 6 rows that give
  the same update.

The marker observations come as :class:`gaitsam.estimators.ekf_markers.MarkerSet`; the
filter's compiled hot path that builds the compressed rows at once is
:func:`gaitsam.estimators.ekf_step_rows.step_rows`, checked against these definitions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.conventions import (
    COORDINATE_INDEX,
    LEG_INDICES,
    MARKER_ROLES,
    N_DOF,
    THETA_M,
)
from gaitsam.estimators.ekf_common import N_BIAS
from gaitsam.estimators.ekf_kinematics import KinematicPredictor, UnitArrays, _skew_rows
from gaitsam.estimators.ekf_markers import MarkerMeasurement, MarkerSet

# Row kinds, for diagnostics.
KIND_P, KIND_Q, KIND_ACC, KIND_GYRO, KIND_C1, KIND_C2, KIND_KNEE = range(7)
KIND_NAMES = ("p", "q", "acc", "gyro", "c1", "c2", "knee_limit")
KNEE_INDICES = (COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"])

# ============================================================================ measurement rows
N_JOINT_STATE = 3 * N_DOF + N_BIAS
"""Columns of a row's Jacobian w.r.t. (q, q̇, q̈, b_a)."""


@dataclass
class Rows:
    """Stacked measurement rows of one step (paper Eq. 3) with their Jacobians.

    ``innovation = y − h`` (Eq. 8) and ``variance`` is the diagonal of R.  A marker row
    depends on the state only through its unit's pose, so its Jacobian is kept as
    ``A`` (w.r.t. the unit's LOCAL twist [v; ω], 6 columns) and the unit's LOCAL
    Jacobian ``J_local[unit]`` (6×18); the other rows (IMU, c1, knee limit) keep theirs
    w.r.t. (q, q̇, q̈, b_a) in ``H_other``.  :attr:`Hz` assembles the full Jacobian
    (m × (3·18 + 9)); ``H_q``, ``H_v``, ``H_a`` and ``H_b`` are its blocks.

    After :func:`compress_marker_rows`, ``n_measurements`` and ``nis_offset`` carry
    what the NIS of the original rows needs.
    """

    innovation: np.ndarray
    variance: np.ndarray
    kind: np.ndarray
    unit: np.ndarray
    group: np.ndarray  # marker measurement index of each row (−1: not a marker row)
    held: np.ndarray  # rows of held (occluded) markers
    A: np.ndarray
    H_other: np.ndarray
    J_local: np.ndarray  # (units, 6, 18)
    n_measurements: int = -1
    nis_offset: float = 0.0

    def __post_init__(self) -> None:
        if self.n_measurements < 0:
            self.n_measurements = self.innovation.size

    def __len__(self) -> int:
        return self.innovation.size

    @property
    def Hz(self) -> np.ndarray:
        """The rows' Jacobian w.r.t. (q, q̇, q̈, b_a): m × (3·18 + 9)."""
        mk = self.group >= 0
        if not mk.any():
            return self.H_other
        H = self.H_other.copy()
        H[mk, :N_DOF] += np.einsum("mi,mij->mj", self.A[mk], self.J_local[self.unit[mk]])
        return H

    @property
    def H_q(self) -> np.ndarray:
        return self.Hz[:, :N_DOF]

    @property
    def H_v(self) -> np.ndarray:
        return self.Hz[:, N_DOF : 2 * N_DOF]

    @property
    def H_a(self) -> np.ndarray:
        return self.Hz[:, 2 * N_DOF : 3 * N_DOF]

    @property
    def H_b(self) -> np.ndarray:
        return self.Hz[:, 3 * N_DOF :]

    def joint_jacobian(self) -> np.ndarray:
        return self.Hz

    def select(self, keep: np.ndarray) -> Rows:
        per_row = ("innovation", "variance", "kind", "unit", "group", "held", "A", "H_other")
        return Rows(**{f: getattr(self, f)[keep] for f in per_row}, J_local=self.J_local)


def compress_marker_rows(rows: Rows) -> Rows:
    """The same update with each unit's marker rows replaced by 6 whitened rows.

    A unit's marker rows are ``ν ≈ A δξ + e`` with δξ = J_local δq its 6-DoF pose
    change and e ~ N(0, R) diagonal.  With ``Aᵀ R⁻¹ A = L Lᵀ`` (Cholesky, 6×6), the rows
    ``Lᵀ J_local δq ≈ L⁻¹ Aᵀ R⁻¹ ν`` with unit variance carry the same information
    (``HᵀR⁻¹H`` and ``HᵀR⁻¹ν`` are unchanged), so the Kalman update of Eq. 8 is the
    same, on ≤ 18 marker rows instead of ~100.  The whitened innovation's part that the
    pose cannot explain, ``νᵀR⁻¹ν − ‖L⁻¹AᵀR⁻¹ν‖²``, goes into ``nis_offset``: the NIS of
    the original rows is that of the compressed ones plus it.
    """
    marker = rows.group >= 0
    if not marker.any():
        return rows
    other = ~marker
    H_marker, z, units, offset = _compress(rows.A[marker], rows.innovation[marker], rows.variance[marker],
                                           rows.unit[marker], rows.J_local)  # fmt: skip
    return _compressed(
        H_marker, z, units, rows.H_other[other], rows.innovation[other], rows.variance[other], rows.kind[other],
        rows.unit[other], rows.J_local, rows.n_measurements, rows.nis_offset + offset,
    )  # fmt: skip


def _compressed(H_marker, z, units, H_other, innovation, variance, kind, unit, J_local, n_measurements, nis_offset):
    """Rows of the compressed marker information (unit variance) followed by the other rows."""
    k, m_other = z.size, innovation.size
    H = np.empty((k + m_other, N_JOINT_STATE))
    H[:k, :N_DOF], H[:k, N_DOF:] = H_marker, 0.0
    H[k:] = H_other
    return Rows(
        np.concatenate([z, innovation]),
        np.concatenate([np.ones(k), variance]),
        np.concatenate([np.full(k, -1), kind]),
        np.concatenate([np.repeat(units, 6), unit]),
        np.full(k + m_other, -1),
        np.zeros(k + m_other, bool),
        np.zeros((k + m_other, 6)),
        H,
        J_local,
        n_measurements=n_measurements,
        nis_offset=nis_offset,
    )


def _compress(
    A: np.ndarray, nu: np.ndarray, variance: np.ndarray, unit: np.ndarray, J_local: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Per unit, marker rows ``ν ≈ A δξ`` (M × 6, variances) → 6 whitened rows ``Lᵀ J_local``.

    Returns the rows' Jacobian w.r.t. q (6·U' × 18), their innovation ``L⁻¹AᵀR⁻¹ν`` (6·U'),
    the units U' (in increasing order) and the NIS part the poses cannot explain.
    """
    units = np.flatnonzero(np.bincount(unit))  # np.unique of these small non-negative indices
    w = 1.0 / variance
    onehot = (unit[None, :] == units[:, None]) * w  # (U', M): each unit's rows, weighted
    N = (onehot @ (A[:, :, None] * A[:, None, :]).reshape(-1, 36)).reshape(-1, 6, 6)  # Aᵀ R⁻¹ A per unit
    g = onehot @ (A * nu[:, None])  # Aᵀ R⁻¹ ν
    try:
        L = np.linalg.cholesky(N)
        T = L.transpose(0, 2, 1)
        z = np.linalg.solve(L, g[:, :, None])[:, :, 0]
        offset = float(w @ (nu * nu) - _sum(z * z, None))
    except np.linalg.LinAlgError:
        # A unit whose rows do not fix its 6-DoF pose (e.g. one side marker at the optimum of
        # the squared c2, whose Jacobian vanishes): the thin QR of the whitened rows instead.
        T, z, offset = _qr_factors(A * np.sqrt(w)[:, None], nu * np.sqrt(w), unit, units)
    H = (T @ J_local[units]).reshape(-1, N_DOF)
    return H, z.ravel(), units, max(offset, 0.0)


def _qr_factors(
    A: np.ndarray, nu: np.ndarray, unit: np.ndarray, units: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Per unit's whitened rows: T (6×6, zero-padded), Qᵀν, and the residual ``‖ν − QQᵀν‖²``
    summed over units."""
    n = units.size
    T, z, offset = np.zeros((n, 6, 6)), np.zeros((n, 6)), 0.0
    for i, u in enumerate(units):
        sel = unit == u
        Q, R = np.linalg.qr(A[sel])
        r = R.shape[0]
        T[i, :r], z[i, :r] = R, Q.T @ nu[sel]
        offset += float(np.sum((nu[sel] - Q @ z[i, :r]) ** 2))
    return T, z, offset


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


_P_Q_KINDS = np.array([KIND_P] * 3 + [KIND_Q] * 4)
_IMU_KINDS = np.array([KIND_ACC] * 3 + [KIND_GYRO] * 3)
_CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])
_XYZ = np.arange(3)
_MINUS_I3 = -np.eye(3)
_sum = np.add.reduce  # np.sum's own reduction, without its Python-level dispatch (µs per call)


def bracelet_table(bracelet: dict[str, dict[str, np.ndarray]], units: tuple[str, ...]) -> np.ndarray:
    """``(units, roles, 7)``: each side marker's calibrated pose (r_c, q_c) in its central frame
    (zeros for the central role and for missing markers), for :func:`marker_blocks`."""
    ref = np.zeros((len(units), len(MARKER_ROLES), 7))
    for ui, unit in enumerate(units):
        for ri, role in enumerate(MARKER_ROLES):
            if ri and role in bracelet.get(unit, {}):
                ref[ui, ri] = bracelet[unit][role]
    return ref


@dataclass
class MarkerBlocks:
    """The 7 rows of each marker of a :class:`MarkerSet`, in its order.

    ``innovation`` and ``variance`` are (k, 7), ``A`` (k, 7, 6) the rows' Jacobian w.r.t.
    the unit's LOCAL twist [v; ω] (None without Jacobians), ``central`` marks the p/q
    rows (the others are c2).
    """

    innovation: np.ndarray
    variance: np.ndarray
    A: np.ndarray | None
    central: np.ndarray


def marker_blocks(
    ms: MarkerSet,
    kin: UnitArrays,
    ref_table: np.ndarray,
    variances: RowVariances,
    squared: bool,
    jacobians: bool,
) -> MarkerBlocks:
    """The rows of every marker at once (Eq. 3: p and q of central markers, c2 of side ones)."""
    u = ms.unit
    Rs, ps, quats = kin.R[u], kin.p[u], kin.quat[u]
    # L(q) of each unit's predicted quaternion and of its conjugate, once per unit: a
    # marker's is its unit's (the same numbers as per marker, in a third of the calls).
    L_unit = _quat_left_rows(kin.quat)
    ref = ref_table[u, ms.role]
    position, quaternion = ms.position, ms.quaternion
    central = ms.role == 0
    alt = np.isfinite(ms.alt_quaternion[:, 0])
    if alt.any():
        # The pose solution (primary or IPPE alternative) closest in orientation to the prediction.
        side_pred = np.einsum("kij,kj->ki", L_unit[u], ref[:, 3:])
        predicted = np.where(central[:, None], quats, side_pred)
        use = alt & (np.abs(_sum(ms.alt_quaternion * predicted, 1)) > np.abs(_sum(quaternion * predicted, 1)))
        position = np.where(use[:, None], ms.alt_position, position)
        quaternion = np.where(use[:, None], ms.alt_quaternion, quaternion)
    k = len(ms)
    innov = np.empty((k, 7))
    var = np.empty((k, 7))
    A = np.zeros((k, 7, 6)) if jacobians else None
    held = ms.held
    c = np.flatnonzero(central)
    if c.size:
        # p = FK(θ): d p_world = R · J_v,local dθ;  q = f(R): q(θ + dθ) = q ⊗ [1, ½ J_ω dθ].
        qc, kq = quaternion[c], quats[c]
        innov[c, :3] = position[c] - ps[c]
        innov[c, 3:] = qc * np.where(_sum(qc * kq, 1) < 0.0, -1.0, 1.0)[:, None] - kq
        held_c = held[c][:, None]
        var[c, :3] = np.where(held_c, variances.occluded, variances.p)
        var[c, 3:] = np.where(held_c, variances.occluded, variances.q)
        if jacobians:
            # w.r.t. the LOCAL twist [v; ω]: d p = R v,  d q = ½ L(q)[:, 1:] ω.
            A[c, :3, :3] = Rs[c]
            A[c, 3:, 3:] = 0.5 * L_unit[u[c], :, 1:]
    s = np.flatnonzero(~central)
    if s.size:
        # c2 (our reading of the paper): the side marker in the predicted central frame.
        r_rel = np.einsum("ki,kij->kj", position[s] - ps[s], Rs[s])
        q_rel = np.einsum("kij,kj->ki", _quat_left_rows(kin.quat * _CONJUGATE)[u[s]], quaternion[s])
        ref_s = ref[s]
        q_rel *= np.where(_sum(q_rel * ref_s[:, 3:], 1) < 0.0, -1.0, 1.0)[:, None]
        d = np.concatenate([r_rel, q_rel], axis=1) - ref_s
        innov[s] = -(d**2) if squared else -d
        var[s] = np.where(held[s], variances.occluded, variances.c2)[:, None]
        if jacobians:
            # R_v → R_v Exp(δ) and p_v → p_v + R_v v for the LOCAL twist [v; δ]:
            # d r = [r]× δ − v;  q_rel → [1, −δ/2] ⊗ q_rel:  d q = −½ R(q_rel)[:, 1:] δ.
            Hc = np.zeros((s.size, 7, 6))
            Hc[:, :3, :3] = _MINUS_I3
            Hc[:, :3, 3:] = _skew_rows(r_rel)
            Hc[:, 3:, 3:] = -0.5 * _quat_right_vector_part(q_rel)
            if squared:
                Hc *= 2.0 * d[:, :, None]
            A[s] = Hc
    return MarkerBlocks(innov, var, A, central)


@dataclass
class ImuRows:
    """The a and Ω rows of a step's IMU samples (6 per sample: a then Ω), Jacobian w.r.t. (q, q̇, q̈, b_a)."""

    innovation: np.ndarray
    variance: np.ndarray
    H: np.ndarray | None
    unit: np.ndarray


def imu_rows(
    kin: UnitArrays,
    unit: np.ndarray,
    acc: np.ndarray,
    gyro: np.ndarray,
    bias: np.ndarray,
    variances: RowVariances,
    jacobians: bool,
) -> ImuRows:
    """Rows of IMU samples ``(unit[i], acc[i], gyro[i])`` (Eq. 1: a = … + b_a, Ω = Rᵀ J_R θ̇)."""
    n = unit.size
    if not n:
        return ImuRows(np.zeros(0), np.zeros(0), np.zeros((0, N_JOINT_STATE)) if jacobians else None, np.zeros(0, int))
    innov = np.empty((n, 6))
    innov[:, :3] = acc - kin.acc[unit] - bias.reshape(-1, 3)[unit]
    innov[:, 3:] = gyro - kin.gyro[unit]
    var = np.empty((n, 6))
    var[:, :3], var[:, 3:] = variances.acc, variances.gyro
    H = None
    if jacobians:
        H = np.zeros((n, 6, N_JOINT_STATE))
        _imu_jacobian_into(H, kin, unit)
        H = H.reshape(6 * n, N_JOINT_STATE)
    return ImuRows(innov.ravel(), var.ravel(), H, np.repeat(unit, 6))


def _imu_jacobian_into(H: np.ndarray, kin: UnitArrays, unit: np.ndarray) -> None:
    """The a and Ω rows' Jacobian w.r.t. (q, q̇, q̈, b_a) into ``H`` (n, 6, 63), zeros elsewhere."""
    H[:, :, : 3 * N_DOF] = kin.imu_jacobian[unit]
    H[np.arange(unit.size)[:, None], _XYZ, 3 * N_DOF + 3 * unit[:, None] + _XYZ] = 1.0  # ∂a/∂b_a = I, its unit


def _imu_arrays(imu: list[tuple[str, np.ndarray, np.ndarray]], units: tuple[str, ...]):
    if not imu:
        return np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3))
    return (
        np.array([units.index(s[0]) for s in imu]),
        np.array([s[1] for s in imu], dtype=float),
        np.array([s[2] for s in imu], dtype=float),
    )


def _constraint_rows(
    q: np.ndarray, with_c1: bool, variances: RowVariances, squared: bool, knee_limit: tuple[float, float] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """c1 rows of joints 7..18 (when ``with_c1``) and the active knee-limit rows:
    innovation, variance, kind and their Jacobian w.r.t. q (m × 18)."""
    knee = [] if knee_limit is None else [j for j in KNEE_INDICES if q[j] > knee_limit[0]]
    n1 = LEG_INDICES.size if with_c1 else 0
    m = n1 + len(knee)
    innov, var, kind, Hq = np.empty(m), np.empty(m), np.empty(m, int), np.zeros((m, N_DOF))
    if with_c1:
        d = q[LEG_INDICES] - THETA_M[LEG_INDICES]
        innov[:n1] = -(d**2) if squared else -d
        var[:n1], kind[:n1] = variances.theta_legs, KIND_C1
        Hq[np.arange(n1), LEG_INDICES] = 2.0 * d if squared else 1.0
    for r, j in enumerate(knee, start=n1):
        limit, v = knee_limit
        innov[r], var[r], kind[r], Hq[r, j] = limit - q[j], v, KIND_KNEE, 1.0
    return innov, var, kind, Hq


def build_rows(
    predictor: KinematicPredictor,
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    bias: np.ndarray,
    *,
    markers: MarkerSet | list[MarkerMeasurement],
    imu: list[tuple[str, np.ndarray, np.ndarray]],
    with_c1: bool,
    variances: RowVariances,
    bracelet: dict[str, dict[str, np.ndarray]],
    constraint_form: str = "squared",
    knee_limit: tuple[float, float] | None = None,
    jacobians: bool = True,
) -> Rows:
    """Measurement rows of Eq. 3 for one step, every row (the gated and literal updates use them).

    Parameters
    ----------
    markers : MarkerSet or list of MarkerMeasurement
        Central markers give p (3 rows) and q (4 rows) of their unit; side markers give
        the unit's c2 rows (7 per marker).  Our reading of the paper's c2: the side marker's
        measured pose expressed in the FK-predicted central frame,
        ``r_l^v(θ) = R_v(θ)ᵀ (r_l,measured − p_v(θ))``, against its calibrated value.
        Central markers' rows come first, then the side markers', each by unit, 7 per marker.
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
    ms = markers if isinstance(markers, MarkerSet) else MarkerSet.from_measurements(markers, units)
    if len(ms) > 1:  # central markers first, then side markers (each by unit): two blocks of rows
        ms = ms.select(np.lexsort((ms.unit, ms.role > 0)))
    imu_unit, acc, gyro = _imu_arrays(imu, units)
    kin = predictor.evaluate_units(q, v, a, imu=bool(imu), jacobians=jacobians)
    n_mk = len(ms)
    mk = marker_blocks(ms, kin, bracelet_table(bracelet, units), variances, constraint_form == "squared", jacobians)
    im = imu_rows(kin, imu_unit, acc, gyro, bias, variances, jacobians)
    c_innov, c_var, c_kind, c_Hq = _constraint_rows(q, with_c1, variances, constraint_form == "squared", knee_limit)
    kinds = np.where(mk.central[:, None], _P_Q_KINDS, KIND_C2)
    H = np.zeros((7 * n_mk + im.innovation.size + c_innov.size, N_JOINT_STATE))
    r = 7 * n_mk + im.innovation.size
    if jacobians:
        H[7 * n_mk : r] = im.H
        H[r:, :N_DOF] = c_Hq
    J_local = kin.J_local if jacobians else np.zeros((len(units), 6, N_DOF))
    return Rows(
        np.concatenate([mk.innovation.ravel(), im.innovation, c_innov]),
        np.concatenate([mk.variance.ravel(), im.variance, c_var]),
        np.concatenate([kinds.ravel(), np.tile(_IMU_KINDS, imu_unit.size), c_kind]),
        np.concatenate([np.repeat(ms.unit, 7), im.unit, np.full(c_innov.size, -1)]),
        np.concatenate([np.repeat(np.arange(n_mk), 7), np.full(H.shape[0] - 7 * n_mk, -1)]),
        np.concatenate([np.repeat(ms.held, 7), np.zeros(H.shape[0] - 7 * n_mk, bool)]),
        np.concatenate(
            [mk.A.reshape(-1, 6) if jacobians else np.zeros((7 * n_mk, 6)), np.zeros((H.shape[0] - 7 * n_mk, 6))]
        ),
        H,
        J_local,
    )


# Quaternion product matrices as signed gathers of (w, x, y, z): one indexing and one
# product instead of sixteen assignments (the same numbers: a sign flip is exact).
_L_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_L_SIGN = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, -1.0, 1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0]])
_R_INDEX = np.array([[1, 2, 3], [0, 3, 2], [3, 0, 1], [2, 1, 0]])
_R_SIGN = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, -1.0], [-1.0, 1.0, 1.0], [1.0, -1.0, 1.0]])


def _quat_left_rows(q: np.ndarray) -> np.ndarray:
    """``L(q)`` with ``q ⊗ p = L(q) p`` (w, x, y, z) for each row of q (k, 4): (k, 4, 4).

    Rows: [w −x −y −z], [x w −z y], [y z w −x], [z −y x w].
    """
    return q[:, _L_INDEX] * _L_SIGN


def _quat_right_vector_part(q: np.ndarray) -> np.ndarray:
    """``R(q)[:, 1:]``, with ``p ⊗ q = R(q) p`` (w, x, y, z), for each row of q (k, 4): (k, 4, 3).

    Rows: [−x −y −z], [w z −y], [−z w x], [y −x w].
    """
    return q[:, _R_INDEX] * _R_SIGN
