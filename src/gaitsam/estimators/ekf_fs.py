"""EKF-FS: the paper's EKF with a Fourier-series state model (Eq. 6–7).

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C "case 2" and Sec. II.D.
Each joint follows ``θ_i(t) = a_i0 + Σ_n a_in cos(nωt) + b_in sin(nωt)`` (Eq. 6),
with t the time since the first sample (the paper's k·T_s).  The state is
``x = [a_0 (18), a_1 (18), b_1 (18), …, a_NH (18), b_NH (18), ω, b_a (9)]`` (the
coefficients in the order of :mod:`gaitsam.series`, the project's one Fourier basis), so
``N_x = (1 + 2N_H)·18 + 1 + 9`` (172 for N_H = 4), and F = I (Eq. 7): the
coefficients are random walks that converge to pseudo-constant values on a
treadmill.  The series' analytic θ̇ and θ̈ feed the IMU predictions; the
measurement Jacobian is the model's analytic one chained through the series
(including the ω column, which grows with t).

A-priori tuning (Sec. II.D): Q = 0.01·I, R = 0.1 for every measurement row,
R_θ = [1 1 1 10 1 10] for c1 and 1e-3 for c2; variances, SI, Q per 1/60 s step.

ω_0: the paper does not say how ω is initialised.  By default it is estimated
from the first ``omega_window_s`` seconds of the heel gyroscopes (the stride is their
fundamental period), falling back on ``stride_frequency_hz``; online, the filter holds
the measurements of that window, then filters them at once (the same estimate as
offline).  ``omega_from_imu = false`` starts at once from ``stride_frequency_hz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaitsam.conventions import N_DOF, ROTATION_INDICES
from gaitsam.estimators.base import ConfigError, check_positive
from gaitsam.estimators.ekf_common import N_BIAS, EkfCommonConfig, leg_variances, wrap_angle
from gaitsam.estimators.ekf_estimator import EkfEstimator
from gaitsam.estimators.ekf_kernels import series_time_basis_into
from gaitsam.estimators.ekf_process import ProcessModel
from gaitsam.estimators.ekf_rows import Rows, RowVariances
from gaitsam.estimators.ekf_stepping import EkfRun
from gaitsam.series import basis_size

STRIDE_PERIOD_RANGE_S = (0.6, 2.0)
"""Plausible stride periods (s) when estimating ω_0 from the heel gyroscopes."""


@dataclass
class EkfFsConfig(EkfCommonConfig):
    """EKF-FS settings; defaults are the paper's a-priori tuning (Sec. II.D).

    Attributes
    ----------
    n_harmonics : int
        N_H, harmonics per joint (paper: 4, from Fig. 5).
    q : float
        Process noise variance of every state element per step (paper: 0.01).
    r : float
        Variance of every measurement row p, q, a, Ω (paper: 0.1).
    r_theta : list of 6 floats
        c1 variances per leg joint (paper: [1 1 1 10 1 10]).
    stride_frequency_hz : float
        ω_0 / 2π when it is not estimated from the data (0.9 Hz: a typical treadmill stride).
    omega_from_imu : bool
        Estimate ω_0 from the first ``omega_window_s`` seconds of the heel gyroscopes.
    omega_window_s : float
        Length of that window.
    """

    n_harmonics: int = 4
    q: float = 0.01
    r: float = 0.1
    r_theta: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0, 1.0, 10.0, 1.0, 10.0]))
    stride_frequency_hz: float = 0.9
    omega_from_imu: bool = True
    omega_window_s: float = 5.0

    def __post_init__(self) -> None:
        self._check_common()
        if not isinstance(self.n_harmonics, int) or isinstance(self.n_harmonics, bool) or self.n_harmonics < 1:
            raise ConfigError(f"n_harmonics must be an integer ≥ 1, got {self.n_harmonics!r}")
        self.q = float(check_positive("q", self.q))
        self.r = float(check_positive("r", self.r))
        self.r_theta = check_positive("r_theta", self.r_theta, length=6)
        self.stride_frequency_hz = float(check_positive("stride_frequency_hz", self.stride_frequency_hz))
        self.omega_window_s = float(check_positive("omega_window_s", self.omega_window_s))
        if not isinstance(self.omega_from_imu, bool):
            raise ConfigError(f"omega_from_imu must be true or false, got {self.omega_from_imu!r}")


def series_time_basis(omega: float, tau: float, n_harmonics: int) -> np.ndarray:
    """Basis values and derivatives at time τ, shape (6, 1 + 2N_H).

    Rows: φ, dφ/dt, d²φ/dt², ∂φ/∂ω, ∂(dφ/dt)/∂ω, ∂(d²φ/dt²)/∂ω of the basis of
    :func:`gaitsam.series.fourier_basis` (columns 1, cos ψ, sin ψ, …, cos N_Hψ,
    sin N_Hψ) at the phase ψ = ωτ (Eq. 6), by the chain rule: ∂/∂t = ω ∂/∂ψ and
    ∂/∂ω = τ ∂/∂ψ.
    """
    return _TimeBasis(n_harmonics)(omega, tau)


class _TimeBasis:
    """:func:`series_time_basis` for one N_H, with its constants computed once.

    It runs twice per filter step (prior and posterior ω), so it evaluates the cosines
    and sines of both orders in one numpy call each and the rest in one compiled call
    (:func:`gaitsam.estimators.ekf_kernels.series_time_basis_into`).  The arithmetic is that of
    :func:`gaitsam.series.fourier_basis` (``nʳ cos(nψ + rπ/2)``), element by element,
    so the values are the same to the bit (``tests/test_ekf_fast_paths.py``).
    """

    def __init__(self, n_harmonics: int) -> None:
        self.k = basis_size(n_harmonics)
        self.n = np.arange(1, n_harmonics + 1, dtype=float)
        self.shift = np.array([[0.0], [np.pi / 2.0]])  # r π/2 for the orders r = 0, 1
        # d²/dψ² of cos nψ and sin nψ is −n² times themselves (and 0 for the constant).
        self.minus_n2 = -np.repeat(np.arange(n_harmonics + 1, dtype=float) ** 2, 2)[1:]

    def __call__(self, omega: float, tau: float) -> np.ndarray:
        arg = np.multiply.outer(np.array([omega * tau]), self.n) + self.shift  # (2, N_H): orders 0, 1
        out = np.empty((6, self.k))
        series_time_basis_into(np.cos(arg), np.sin(arg), self.n, self.minus_n2, omega, tau, out)  # compiled
        return out


class FourierSeries(ProcessModel):
    """Eq. 6–7: Fourier coefficients per joint, a common pulsation ω, and b_a; F = I."""

    inverse_factor_update = True  # n = 172: products beat the triangular solve (kalman_update)

    def __init__(self, config: EkfFsConfig, omega0: float) -> None:
        self.cfg = config
        self.n_h = config.n_harmonics
        self.k = basis_size(self.n_h)
        self.n_coef = self.k * N_DOF
        self.i_omega = self.n_coef
        self.n = self.n_coef + 1 + N_BIAS
        self.omega0 = omega0
        self.t0 = 0.0
        self._q_rate = config.q / config.reference_step_s
        self._diagonal = np.diag_indices(self.n)
        self._cache: tuple = (None, None)
        self._time_basis = _TimeBasis(self.n_h)

    def _tau(self, t: float) -> float:
        return t - self.t0

    def initial_state(self, q0: np.ndarray, t0: float) -> tuple[np.ndarray, np.ndarray]:
        self.t0 = t0
        self._cache = (None, None)
        x = np.zeros(self.n)
        x[:N_DOF] = q0  # a_0 from inverse geometry, a_n = b_n = 0
        x[self.i_omega] = self.omega0
        return x, self.cfg.p0 * np.eye(self.n)

    def predict(self, x: np.ndarray, P: np.ndarray, dt: float) -> None:
        if dt > 0.0:
            P[self._diagonal] += self._q_rate * dt  # F = I (Eq. 7)

    def coefficients(self, x: np.ndarray) -> np.ndarray:
        """(1 + 2N_H, 18) in :mod:`gaitsam.series` order: a_0, a_1, b_1, …, a_NH, b_NH."""
        return x[: self.n_coef].reshape(self.k, N_DOF)

    def joint_state(self, x: np.ndarray, t: float):
        B = self._basis(x[self.i_omega], t)
        C = self.coefficients(x)
        q, v, a = B[:3] @ C
        return q, v, a, x[self.i_omega + 1 :].copy()

    def _basis(self, omega: float, t: float) -> np.ndarray:
        """:func:`series_time_basis` at (ω, t), kept for the next calls of the same step."""
        key = (float(omega), float(t))
        if self._cache[0] != key:
            self._cache = (key, self._time_basis(omega, self._tau(t)))
        return self._cache[1]

    def _chain(self, x: np.ndarray, t: float, orders: int) -> tuple[np.ndarray, np.ndarray]:
        """The basis rows of θ, θ̇, θ̈ (first ``orders``) and their ω-derivatives (orders × 18)."""
        B = self._basis(x[self.i_omega], t)
        return B[:orders], B[3 : 3 + orders] @ self.coefficients(x)

    def _jacobian_times(self, M: np.ndarray, basis: np.ndarray, d_omega: np.ndarray, bias: bool) -> np.ndarray:
        """``J_z M`` for M (n × c, C-ordered), with J_z = ∂(θ, θ̇, θ̈ [, b_a])/∂x of the series.

        J_z is sparse: derivative r of θ_j is Σ_k basis[r, k] x[18k + j] plus its ω term.  M's
        coefficient rows, read as (1 + 2N_H) × (18·c), make the basis part one matrix product
        ``basis @ M`` (no copy, no batch of small products); the ω and b_a rows are added.
        """
        o, c = basis.shape[0], M.shape[1]
        out = np.empty((o * N_DOF + (N_BIAS if bias else 0), c))
        theta = out[: o * N_DOF]
        np.matmul(basis, M[: self.n_coef].reshape(self.k, N_DOF * c), out=theta.reshape(o, N_DOF * c))
        theta += d_omega.reshape(-1, 1) * M[self.i_omega]
        if bias:
            out[o * N_DOF :] = M[self.i_omega + 1 :]
        return out

    def state_jacobian(self, rows: Rows, x: np.ndarray, t: float) -> np.ndarray:
        basis, d_omega = self._chain(x, t, 3)
        Hz = rows.joint_jacobian()
        m = len(rows)
        H = np.zeros((m, self.n))
        H[:, : self.n_coef] = np.einsum("mrj,rk->mkj", Hz[:, : 3 * N_DOF].reshape(m, 3, N_DOF), basis).reshape(m, -1)
        H[:, self.i_omega] = Hz[:, : 3 * N_DOF] @ d_omega.reshape(-1)
        H[:, self.i_omega + 1 :] = Hz[:, 3 * N_DOF :]
        return H

    def innovation_terms(self, P: np.ndarray, rows: Rows, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``P Hᵀ`` and ``H P Hᵀ`` through the joint space: H = H_z J_z, with H_z the rows'
        Jacobian w.r.t. (θ, θ̇, θ̈, b_a) (m × 63), so H P = H_z (J_z P) and
        H P Hᵀ = H_z J_z (P Hᵀ): products through 63 columns instead of 172.  P Hᵀ is taken
        as (H P)ᵀ: P is symmetric (the update keeps it so to the bit, ``kalman_update``)."""
        basis, d_omega = self._chain(x, t, 3)
        Hz = rows.joint_jacobian()
        HP = Hz @ self._jacobian_times(P, basis, d_omega, True)  # H P = H_z (J_z P) (m × n)
        HPHt = Hz @ self._jacobian_times(np.ascontiguousarray(HP.T), basis, d_omega, True)  # H_z J_z (P Hᵀ)
        return HP.T, HPHt

    def theta_jacobian(self, x: np.ndarray, t: float) -> np.ndarray:
        """∂θ/∂x (18×n)."""
        basis, d_omega = self._chain(x, t, 1)
        J = np.zeros((N_DOF, self.n))
        J[:, : self.n_coef] = np.kron(basis[0][None, :], np.eye(N_DOF))
        J[:, self.i_omega] = d_omega[0]
        return J

    def normalise(self, x: np.ndarray) -> None:
        x[ROTATION_INDICES] = wrap_angle(x[ROTATION_INDICES])  # θ (CA) or a_0 (FS) of the angles

    def q_covariance(self, x: np.ndarray, P: np.ndarray, t: float) -> np.ndarray:
        basis, d_omega = self._chain(x, t, 1)
        U = np.ascontiguousarray(self._jacobian_times(P, basis, d_omega, False).T)  # P J_θᵀ, P symmetric
        return self._jacobian_times(U, basis, d_omega, False)  # J_θ P J_θᵀ


def stride_pulsation_from_gyros(imu: dict[str, list]) -> float | None:
    """ω (rad/s) from the autocorrelation of the heel gyroscopes over the first seconds.

    ``imu[unit]`` holds a unit's first IMU samples (:class:`gaitsam.session.ImuSample`).
    The stride is the fundamental period of a heel's angular velocity; the first
    autocorrelation peak within :data:`STRIDE_PERIOD_RANGE_S` gives it.  None when
    there is not enough data or no clear peak.
    """
    scores, rate = None, None
    for unit in ("heel_r", "heel_l"):
        samples = imu.get(unit, [])
        if len(samples) < 10:
            continue
        t = np.array([s.t for s in samples])
        gyro = np.array([s.gyro for s in samples])
        g = gyro - gyro.mean(axis=0)
        dt = float(np.median(np.diff(t)))
        if g.shape[0] * dt < 2 * STRIDE_PERIOD_RANGE_S[0]:
            continue
        ac = sum(np.correlate(g[:, j], g[:, j], mode="full")[g.shape[0] - 1 :] for j in range(3))
        ac = ac / np.arange(g.shape[0], 0, -1)  # unbiased
        scores = ac if scores is None else scores[: ac.size] + ac[: scores.size]
        rate = dt
    if scores is None:
        return None
    lo, hi = int(STRIDE_PERIOD_RANGE_S[0] / rate), min(int(STRIDE_PERIOD_RANGE_S[1] / rate), scores.size - 2)
    if hi <= lo + 2:
        return None
    seg = scores[lo:hi]
    k = int(np.argmax(seg))
    if seg[k] <= 0.0 or k in (0, seg.size - 1):
        return None
    # Parabolic refinement of the peak.
    y0, y1, y2 = seg[k - 1], seg[k], seg[k + 1]
    denom = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / denom if denom != 0 else 0.0
    period = (lo + k + shift) * rate
    return 2.0 * np.pi / period


class EkfFs(EkfEstimator):
    """The paper's EKF-FS (Eq. 6–8) with its a-priori tuning.

    Notes
    -----
    Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
    Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021.

    Attributes
    ----------
    omega0_ : float
        The initial pulsation used by the last :meth:`estimate` (rad/s).
    omega0_source_ : str
        ``"imu"`` or ``"config"``.
    """

    name = "ekf-fs"

    def __init__(self, config: EkfFsConfig | None = None) -> None:
        self.config = config if config is not None else EkfFsConfig()
        self.omega0_ = 2.0 * np.pi * self.config.stride_frequency_hz
        self.omega0_source_ = "config"

    def warm_up_s(self) -> float | None:
        """The first ``omega_window_s`` of the heel gyroscopes give ω_0 (None when from the config)."""
        return self.config.omega_window_s if self.config.omega_from_imu else None

    def warm_up(self, imu: dict[str, list]) -> None:
        self.omega0_, self.omega0_source_ = 2.0 * np.pi * self.config.stride_frequency_hz, "config"
        w = stride_pulsation_from_gyros(imu)
        if w is not None:
            self.omega0_, self.omega0_source_ = float(w), "imu"

    def make_process_model(self) -> FourierSeries:
        return FourierSeries(self.config, self.omega0_)

    def row_variances(self) -> RowVariances:
        c = self.config
        return RowVariances(
            p=c.r, q=c.r, acc=c.r, gyro=c.r, theta_legs=leg_variances(c.r_theta), c2=c.r_c2, occluded=c.r_occluded
        )

    def extra_diagnostics(self, run: EkfRun) -> dict:
        proc: FourierSeries = run.process
        return {
            "omega0": float(self.omega0_),
            "omega0_source": self.omega0_source_,
            "omega_final": float(run.x[proc.i_omega]),
            "fourier_coefficients": proc.coefficients(run.x).T.copy(),  # (18, 1 + 2N_H), as the report reads
            "n_harmonics": int(proc.n_h),
        }
