"""The EKF's measurement model: the rows of Eq. 3 with their analytic Jacobians.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.A, II.C.

- the predictions come from :class:`gaitsam.estimators.ekf_kinematics.KinematicPredictor`;
- :func:`build_rows`: the rows of Eq. 3 for the measurements available at one
  step — p and q of each seen central marker, a and Ω of each IMU sample, c1 and
  c2 — with their variances, innovations and Jacobians w.r.t. (q, q̇, q̈, b_a).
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
from gaitsam.estimators.ekf_kinematics import KinematicPredictor, UnitKinematics

# Row kinds, for diagnostics.
KIND_P, KIND_Q, KIND_ACC, KIND_GYRO, KIND_C1, KIND_C2, KIND_KNEE = range(7)
KIND_NAMES = ("p", "q", "acc", "gyro", "c1", "c2", "knee_limit")
KNEE_INDICES = (COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"])

# ============================================================================ measurement rows
N_JOINT_STATE = 3 * N_DOF + N_BIAS
"""Columns of a row's Jacobian w.r.t. (q, q̇, q̈, b_a)."""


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
class MarkerSet:
    """The marker observations of one step as arrays, one row per marker (and camera).

    ``unit`` indexes :attr:`KinematicPredictor.units`, ``role`` indexes
    :data:`gaitsam.conventions.MARKER_ROLES` (0: central); ``alt_*`` hold the other
    solution of the planar pose problem (IPPE), NaN when there is none.
    """

    unit: np.ndarray
    role: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    held: np.ndarray
    alt_position: np.ndarray
    alt_quaternion: np.ndarray

    def __len__(self) -> int:
        return self.unit.size

    @classmethod
    def empty(cls) -> MarkerSet:
        return cls(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, bool),
                   np.zeros((0, 3)), np.zeros((0, 4)))  # fmt: skip

    @classmethod
    def concatenate(cls, sets: list[MarkerSet]) -> MarkerSet:
        sets = [m for m in sets if len(m)]
        if not sets:
            return cls.empty()
        if len(sets) == 1:
            return sets[0]
        return cls(*(np.concatenate([getattr(m, f) for m in sets]) for f in cls.__dataclass_fields__))

    def select(self, keep: np.ndarray) -> MarkerSet:
        return MarkerSet(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))

    @classmethod
    def from_measurements(cls, markers: list[MarkerMeasurement], units: tuple[str, ...]) -> MarkerSet:
        if not markers:
            return cls.empty()
        nan3, nan4 = np.full(3, np.nan), np.full(4, np.nan)
        return cls(
            np.array([units.index(m.unit) for m in markers]),
            np.array([MARKER_ROLES.index(m.role) for m in markers]),
            np.array([m.position for m in markers], dtype=float),
            np.array([m.quaternion for m in markers], dtype=float),
            np.array([m.held for m in markers]),
            np.array([nan3 if m.alt_position is None else m.alt_position for m in markers], dtype=float),
            np.array([nan4 if m.alt_quaternion is None else m.alt_quaternion for m in markers], dtype=float),
        )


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
    idx = np.flatnonzero(marker)
    idx = idx[np.argsort(rows.unit[idx], kind="stable")]  # each unit's rows together
    unit = rows.unit[idx]
    starts = np.flatnonzero(np.r_[True, unit[1:] != unit[:-1]])
    units = unit[starts]
    w = 1.0 / rows.variance[idx]
    A, nu = rows.A[idx], rows.innovation[idx]
    try:
        N = np.add.reduceat(A[:, :, None] * (w[:, None] * A)[:, None, :], starts)  # Aᵀ R⁻¹ A per unit
        g = np.add.reduceat(A * (w * nu)[:, None], starts)  # Aᵀ R⁻¹ ν
        L = np.linalg.cholesky(N)
        T = np.swapaxes(L, 1, 2)
        z = np.linalg.solve(L, g[:, :, None])[:, :, 0]
        offset = float(np.sum(w * nu * nu) - np.sum(z * z))
    except np.linalg.LinAlgError:
        # A unit whose rows do not fix its 6-DoF pose (e.g. one side marker at the optimum of
        # the squared c2, whose Jacobian vanishes): the thin QR of the whitened rows instead.
        T, z, offset = _qr_factors(A * np.sqrt(w)[:, None], nu * np.sqrt(w), np.r_[starts, unit.size])
    k = 6 * units.size
    m_other = int(np.count_nonzero(other))
    H = np.zeros((k + m_other, rows.H_other.shape[1]))
    H[:k, :N_DOF] = (T @ rows.J_local[units]).reshape(k, N_DOF)
    H[k:] = rows.H_other[other]
    return Rows(
        np.concatenate([z.ravel(), rows.innovation[other]]),
        np.concatenate([np.ones(k), rows.variance[other]]),
        np.concatenate([np.full(k, -1), rows.kind[other]]),
        np.concatenate([np.repeat(units, 6), rows.unit[other]]),
        np.full(k + m_other, -1),
        np.zeros(k + m_other, bool),
        np.zeros((k + m_other, 6)),
        H,
        rows.J_local,
        n_measurements=rows.n_measurements,
        nis_offset=rows.nis_offset + max(offset, 0.0),
    )


def _qr_factors(A: np.ndarray, nu: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Per block ``bounds[i]:bounds[i+1]`` of whitened rows: T (6×6, zero-padded), Qᵀν, and
    the residual ``‖ν − QQᵀν‖²`` summed over blocks."""
    n = bounds.size - 1
    T, z, offset = np.zeros((n, 6, 6)), np.zeros((n, 6)), 0.0
    for i in range(n):
        a, b = bounds[i], bounds[i + 1]
        Q, R = np.linalg.qr(A[a:b])
        r = R.shape[0]
        T[i, :r], z[i, :r] = R, Q.T @ nu[a:b]
        offset += float(np.sum((nu[a:b] - Q @ z[i, :r]) ** 2))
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
    """Measurement rows of Eq. 3 for one step.

    Parameters
    ----------
    markers : MarkerSet or list of MarkerMeasurement
        Central markers give p (3 rows) and q (4 rows) of their unit; side markers give
        the unit's c2 rows (7 per marker).  PAPER.md's reading of c2: the side marker's
        measured pose expressed in the FK-predicted central frame,
        ``r_l^v(θ) = R_v(θ)ᵀ (r_l,measured − p_v(θ))``, against its calibrated value.
        Rows come in the markers' order, 7 per marker.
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
    marker_units = np.unique(ms.unit)
    imu_units = sorted({s[0] for s in imu}, key=units.index)
    poses, imus = predictor.evaluate(q, v, a, [units[i] for i in marker_units], imu_units, jacobians=jacobians)
    knee = [] if knee_limit is None else [j for j in KNEE_INDICES if q[j] > knee_limit[0]]
    n_mk = len(ms)
    m = 7 * n_mk + 6 * len(imu) + (LEG_INDICES.size if with_c1 else 0) + len(knee)
    J_local = np.zeros((len(units), 6, N_DOF))
    if jacobians:
        for unit, k in poses.items():
            J_local[units.index(unit)] = k.J_local
    out = Rows(np.empty(m), np.empty(m), np.empty(m, int), np.empty(m, int), np.full(m, -1), np.zeros(m, bool),
               np.zeros((m, 6)), np.zeros((m, N_JOINT_STATE)), J_local)  # fmt: skip
    squared = constraint_form == "squared"
    if n_mk:
        _marker_rows(out, ms, [poses.get(u) for u in units], [bracelet.get(u, {}) for u in units], variances,
                     squared, jacobians)  # fmt: skip
        out.unit[: 7 * n_mk] = np.repeat(ms.unit, 7)
        out.group[: 7 * n_mk] = np.repeat(np.arange(n_mk), 7)
        out.held[: 7 * n_mk] = np.repeat(ms.held, 7)
    r = 7 * n_mk
    for unit, acc, gyro in imu:
        pred, ui = imus[unit], units.index(unit)
        rows = slice(r, r + 6)
        out.innovation[r : r + 3] = acc - pred.acc - bias[3 * ui : 3 * ui + 3]
        out.innovation[r + 3 : r + 6] = gyro - pred.gyro
        out.variance[r : r + 3], out.variance[r + 3 : r + 6] = variances.acc, variances.gyro
        out.kind[rows], out.unit[rows] = _IMU_KINDS, ui
        if jacobians:
            H = out.H_other
            H[r : r + 3, :N_DOF], H[r : r + 3, N_DOF : 2 * N_DOF] = pred.acc_dq, pred.acc_dv
            H[r : r + 3, 2 * N_DOF : 3 * N_DOF] = pred.acc_da
            H[r : r + 3, 3 * N_DOF + 3 * ui : 3 * N_DOF + 3 * ui + 3] = np.eye(3)
            H[r + 3 : r + 6, :N_DOF], H[r + 3 : r + 6, N_DOF : 2 * N_DOF] = pred.gyro_dq, pred.gyro_dv
        r += 6
    if with_c1:
        d = q[LEG_INDICES] - THETA_M[LEG_INDICES]
        rows = slice(r, r + LEG_INDICES.size)
        out.innovation[rows] = -(d**2) if squared else -d
        out.variance[rows], out.kind[rows], out.unit[rows] = variances.theta_legs, KIND_C1, -1
        out.H_other[r + np.arange(LEG_INDICES.size), LEG_INDICES] = 2.0 * d if squared else 1.0
        r += LEG_INDICES.size
    for j in knee:
        limit, var = knee_limit
        out.innovation[r], out.variance[r], out.kind[r], out.unit[r] = limit - q[j], var, KIND_KNEE, -1
        out.H_other[r, j] = 1.0
        r += 1
    return out


def _marker_rows(
    out: Rows,
    ms: MarkerSet,
    poses: list[UnitKinematics | None],
    bracelet: list[dict[str, np.ndarray]],
    variances: RowVariances,
    squared: bool,
    jacobians: bool,
) -> None:
    """Fill the 7 rows of every marker (central markers first, as ``ms`` is sorted), all
    markers at once: each row gathers its unit's FK pose."""
    seen = [k for k in poses if k is not None]
    i = np.cumsum([k is not None for k in poses]) - 1  # unit index → row of the stacked poses
    u = i[ms.unit]
    Rs = np.stack([k.R for k in seen])[u]
    ps = np.stack([k.p for k in seen])[u]
    quats = np.stack([k.quat for k in seen])[u]
    ref = np.zeros((len(poses), len(MARKER_ROLES), 7))  # the side markers' calibrated pose in the central frame
    for ui, roles in enumerate(bracelet):
        for ri, role in enumerate(MARKER_ROLES[1:], start=1):
            if role in roles:
                ref[ui, ri] = roles[role]
    ref = ref[ms.unit, ms.role]
    position, quaternion = ms.position, ms.quaternion
    central = ms.role == 0
    alt = np.isfinite(ms.alt_quaternion[:, 0])
    if alt.any():
        # The pose solution (primary or IPPE alternative) closest in orientation to the prediction.
        side_pred = np.einsum("kij,kj->ki", _quat_left_rows(quats), ref[:, 3:])
        predicted = np.where(central[:, None], quats, side_pred)
        use = alt & (np.abs(np.sum(ms.alt_quaternion * predicted, 1)) > np.abs(np.sum(quaternion * predicted, 1)))
        position = np.where(use[:, None], ms.alt_position, position)
        quaternion = np.where(use[:, None], ms.alt_quaternion, quaternion)
    held = ms.held
    n_c = int(np.count_nonzero(central))
    if n_c:
        c = slice(0, 7 * n_c)
        # p = FK(θ): d p_world = R · J_v,local dθ;  q = f(R): q(θ + dθ) = q ⊗ [1, ½ J_ω dθ].
        qc, kq = quaternion[:n_c], quats[:n_c]
        innov = np.empty((n_c, 7))
        innov[:, :3] = position[:n_c] - ps[:n_c]
        innov[:, 3:] = qc * np.where(np.sum(qc * kq, 1) < 0.0, -1.0, 1.0)[:, None] - kq
        out.innovation[c] = innov.ravel()
        var = np.empty((n_c, 7))
        var[:, :3] = np.where(held[:n_c], variances.occluded, variances.p)[:, None]
        var[:, 3:] = np.where(held[:n_c], variances.occluded, variances.q)[:, None]
        out.variance[c] = var.ravel()
        out.kind[c] = np.tile(_P_Q_KINDS, n_c)
        if jacobians:
            # w.r.t. the LOCAL twist [v; ω]: d p = R v,  d q = ½ L(q)[:, 1:] ω.
            block = np.zeros((n_c, 7, 6))
            block[:, :3, :3] = Rs[:n_c]
            block[:, 3:, 3:] = 0.5 * _quat_left_rows(kq)[:, :, 1:]
            out.A[c] = block.reshape(-1, 6)
    n_s = len(ms) - n_c
    if n_s:
        c = slice(7 * n_c, 7 * len(ms))
        # c2 (PAPER.md reading): the side marker in the predicted central frame.
        r_rel = np.einsum("ki,kij->kj", position[n_c:] - ps[n_c:], Rs[n_c:])
        kq = quats[n_c:] * np.array([1.0, -1.0, -1.0, -1.0])
        q_rel = np.einsum("kij,kj->ki", _quat_left_rows(kq), quaternion[n_c:])
        ref_s = ref[n_c:]
        q_rel *= np.where(np.sum(q_rel * ref_s[:, 3:], 1) < 0.0, -1.0, 1.0)[:, None]
        d = np.hstack([r_rel, q_rel]) - ref_s
        out.innovation[c] = (-(d**2) if squared else -d).ravel()
        out.variance[c] = np.repeat(np.where(held[n_c:], variances.occluded, variances.c2), 7)
        out.kind[c] = KIND_C2
        if jacobians:
            # R_v → R_v Exp(δ) and p_v → p_v + R_v v for the LOCAL twist [v; δ]:
            # d r = [r]× δ − v;  q_rel → [1, −δ/2] ⊗ q_rel:  d q = −½ R(q_rel)[:, 1:] δ.
            Hc = np.zeros((n_s, 7, 6))
            x, y, z = r_rel[:, 0], r_rel[:, 1], r_rel[:, 2]
            Hc[:, 0, 0] = Hc[:, 1, 1] = Hc[:, 2, 2] = -1.0
            Hc[:, 0, 4], Hc[:, 0, 5] = -z, y
            Hc[:, 1, 3], Hc[:, 1, 5] = z, -x
            Hc[:, 2, 3], Hc[:, 2, 4] = -y, x
            Hc[:, 3:, 3:] = -0.5 * _quat_right_vector_part(q_rel)
            if squared:
                Hc *= 2.0 * d[:, :, None]
            out.A[c] = Hc.reshape(-1, 6)


def _quat_left_rows(q: np.ndarray) -> np.ndarray:
    """``L(q)`` with ``q ⊗ p = L(q) p`` (w, x, y, z) for each row of q (k, 4): (k, 4, 4)."""
    w, x, y, z = q.T
    out = np.empty((q.shape[0], 4, 4))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2], out[:, 0, 3] = w, -x, -y, -z
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2], out[:, 1, 3] = x, w, -z, y
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2], out[:, 2, 3] = y, z, w, -x
    out[:, 3, 0], out[:, 3, 1], out[:, 3, 2], out[:, 3, 3] = z, -y, x, w
    return out


def _quat_right_vector_part(q: np.ndarray) -> np.ndarray:
    """``R(q)[:, 1:]``, with ``p ⊗ q = R(q) p`` (w, x, y, z), for each row of q (k, 4): (k, 4, 3)."""
    w, x, y, z = q.T
    out = np.empty((q.shape[0], 4, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = -x, -y, -z
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = w, z, -y
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = -z, w, x
    out[:, 3, 0], out[:, 3, 1], out[:, 3, 2] = y, -x, w
    return out
