"""Fourier periodicity family: q_k tied to a slowly varying Fourier series of the gait phase.

The smoother's form of EKF-FS (paper Eq. 6–7, N_H = 4), in the one basis of
:mod:`gaitsam.series`:

    q(t) ≈ a₀ + Σₙ aₙ cos(n φ(t)) + bₙ sin(n φ(t)),     q̇(t) ≈ ω(t) · ∂q/∂φ

with three changes that keep it valid when cadence drifts:

- the phase is a variable ``P(k) = [φ_k, ω_k]`` per node, integrated from the
  frequency: ``φ_k+1 = φ_k + Δt ω_k`` and ``ω`` a random walk (:func:`phase_factor`);
  the paper's fixed ``ω t`` is the special case of zero process noise;
- the coefficients ``c = [a₀, a₁, b₁, …, a_H, b_H]`` (18 each) live at coefficient
  nodes ``C(j)`` every ``node_spacing_s``, linearly interpolated in time between
  ``C(j)`` and ``C(j+1)``, with a random walk between consecutive nodes
  (:func:`coefficient_random_walk`);
- the series ties both q_k and q̇_k (:class:`FourierResidual`), so the joint
  velocities are defined without a separate motion prior.

The residual is nonlinear in φ and ω only; its Jacobians are analytic:
``∂r/∂c = −w (β(φ)ᵀ ⊗ I₁₈)`` for interpolation weight ``w`` and
``∂r_q/∂φ = −β'(φ)·c``, ``∂r_v/∂φ = −ω β''(φ)·c``, ``∂r_v/∂ω = −β'(φ)·c``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from gaitsam.config import check_bool, check_count, check_positive_fields
from gaitsam.conventions import COORDINATE_INDEX, N_DOF, TRANSLATION_INDICES
from gaitsam.series import basis_size, evaluate_series, fourier_basis, fourier_basis_derivatives

from . import keys
from .adapter import Bundle, Residual
from .family import Family
from .priors import linear_factor, vector_prior


@dataclass
class FourierConfig:
    """``[fourier]``: Fourier periodicity (paper Eq. 6, N_H = 4).

    Attributes
    ----------
    enabled
    harmonics
        N_H.
    node_spacing_s
        Seconds between coefficient nodes.
    angle_sigma_deg, translation_sigma_m, velocity_factor
        Deviations of q from the series, and of q̇ (σ_v = factor · σ_q).
    coefficient_walk_sigma
        Random walk of the coefficients per √s.
    coefficient_prior_sigma
        Weak prior on the first coefficient node of a problem, around its initial fit
        (rad or m): until a stride has been seen the 162 coefficients are not
        determined by the data (online, the first updates would be indeterminate).
    phase_sigma, frequency_walk_sigma
        Phase-integration and frequency random-walk noises per √s.
    frequency_hz
        Stride frequency where it cannot be estimated from the data (online start).
    rounds
        Batch: rounds of block-coordinate descent between the trajectory and the series.
    """

    enabled: bool = False
    harmonics: int = 4
    node_spacing_s: float = 2.0
    angle_sigma_deg: float = 3.0
    translation_sigma_m: float = 0.01
    velocity_factor: float = 20.0
    coefficient_walk_sigma: float = 0.02
    coefficient_prior_sigma: float = 1.0
    phase_sigma: float = 0.05
    frequency_walk_sigma: float = 0.1
    frequency_hz: float = 0.9
    rounds: int = 3

    def __post_init__(self) -> None:
        check_bool("fourier.enabled", self.enabled)
        check_count("fourier.harmonics", self.harmonics)
        check_count("fourier.rounds", self.rounds)
        check_positive_fields(
            self,
            (
                "node_spacing_s",
                "angle_sigma_deg",
                "translation_sigma_m",
                "velocity_factor",
                "coefficient_walk_sigma",
                "coefficient_prior_sigma",
                "phase_sigma",
                "frequency_walk_sigma",
                "frequency_hz",
            ),
            "fourier.",
        )

    def sigmas(self) -> tuple[np.ndarray, np.ndarray]:
        """Standard deviations of q and q̇ about the series (18 each, SI)."""
        q_sig = np.full(N_DOF, np.deg2rad(self.angle_sigma_deg))
        q_sig[TRANSLATION_INDICES] = self.translation_sigma_m
        return q_sig, self.velocity_factor * q_sig


def coefficient_dimension(harmonics: int) -> int:
    """Size of one coefficient vector: ``18 · (1 + 2 N_H)``."""
    return N_DOF * basis_size(harmonics)


def fourier_error(
    q: np.ndarray,
    v: np.ndarray,
    c0: np.ndarray,
    c1: np.ndarray,
    phase_frequency: np.ndarray,
    weight: float,
    harmonics: int,
    want_jacobians: bool = False,
) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """Residual ``[q − q_F; q̇ − q̇_F]`` (36,) with ``c = (1−w) c0 + w c1``.

    Jacobian blocks in key order ``[q, v, c0, c1, p]``.
    """
    phi, omega = float(phase_frequency[0]), float(phase_frequency[1])
    b0, b1, b2 = fourier_basis_derivatives(phi, harmonics, 2)
    nb = b0.size
    c = ((1.0 - weight) * np.asarray(c0) + weight * np.asarray(c1)).reshape(nb, N_DOF)
    dq_dphi = b1 @ c
    e = np.concatenate([np.asarray(q) - b0 @ c, np.asarray(v) - omega * dq_dphi])
    if not want_jacobians:
        return e, None
    I = np.eye(N_DOF)
    Bc = -np.vstack([np.kron(b0[None, :], I), omega * np.kron(b1[None, :], I)])  # c stacked harmonic-major
    H_q = np.vstack([I, np.zeros((N_DOF, N_DOF))])
    H_v = np.vstack([np.zeros((N_DOF, N_DOF)), I])
    H_p = np.zeros((2 * N_DOF, 2))
    H_p[:N_DOF, 0] = -dq_dphi
    H_p[N_DOF:, 0] = -omega * (b2 @ c)
    H_p[N_DOF:, 1] = -dq_dphi
    return e, [H_q, H_v, (1.0 - weight) * Bc, weight * Bc, H_p]


class FourierResidual(Residual):
    """``[q_k − q_F; q̇_k − q̇_F]`` on keys ``[q_k, q̇_k, C_j, C_j+1, P_k]`` (weight of C_j+1: ``weight``)."""

    __slots__ = ("harmonics", "weight")

    linear_in = "qv"

    def __init__(self, k: int, j: int, weight: float, harmonics: int, noise) -> None:
        super().__init__([keys.Q(k), keys.V(k), keys.C(j), keys.C(j + 1), keys.P(k)], noise)
        self.weight = float(weight)
        self.harmonics = int(harmonics)

    def evaluate(self, values, jacobians=False):
        return fourier_error(*(values.atVector(key) for key in self.keys), self.weight, self.harmonics, jacobians)


def phase_factor(k: int, dt: float, phase_sigma: float, frequency_sigma: float):
    """``[φ_k+1 − φ_k − Δt ω_k; ω_k+1 − ω_k]`` with random-walk noise (linear)."""
    A0 = -np.array([[1.0, dt], [0.0, 1.0]])
    sqrt_info = 1.0 / (np.array([phase_sigma, frequency_sigma]) * np.sqrt(max(dt, 1e-9)))
    return linear_factor([(keys.P(k), A0), (keys.P(k + 1), np.eye(2))], np.zeros(2), sqrt_info)


def coefficient_random_walk(j: int, dt: float, harmonics: int, sigma: float):
    """Random walk ``C(j+1) − C(j) ~ N(0, σ² Δt)`` between coefficient nodes (linear)."""
    n = coefficient_dimension(harmonics)
    sqrt_info = np.full(n, 1.0 / (sigma * np.sqrt(max(dt, 1e-9))))
    return linear_factor([(keys.C(j), -np.eye(n)), (keys.C(j + 1), np.eye(n))], np.zeros(n), sqrt_info)


def gait_frequency(t: np.ndarray, q: np.ndarray, band_hz: tuple[float, float] = (0.4, 1.6)) -> float | None:
    """Stride frequency (rad/s) from the spectral peak of the hip flexion angles, or None.

    Both hips oscillate once per stride; their summed power spectrum peaks at the
    stride frequency inside ``band_hz`` (slow walking to running strides).  None when
    the trajectory is too short to resolve the band.
    """
    t = np.asarray(t, dtype=float)
    if t.size < 16 or t[-1] - t[0] < 2.0 / band_hz[0]:
        return None
    grid = np.linspace(t[0], t[-1], t.size)
    dt = grid[1] - grid[0]
    power = np.zeros(t.size // 2 + 1)
    for name in ("hip_flexion_r", "hip_flexion_l"):
        x = np.interp(grid, t, q[:, COORDINATE_INDEX[name]])
        x = (x - x.mean()) * np.hanning(x.size)
        power += np.abs(np.fft.rfft(x, n=t.size)) ** 2
    freqs = np.fft.rfftfreq(t.size, dt)
    band = (freqs >= band_hz[0]) & (freqs <= band_hz[1])
    i = np.flatnonzero(band)[int(np.argmax(power[band]))]
    # Parabolic interpolation of the peak for sub-bin resolution.
    f = freqs[i]
    if 0 < i < power.size - 1:
        a, b, c = np.log(power[i - 1 : i + 2] + 1e-30)
        if a - 2 * b + c != 0:
            f += 0.5 * (a - c) / (a - 2 * b + c) * (freqs[1] - freqs[0])
    return float(2 * np.pi * f)


class FourierFamily(Family):
    """Phase per node, coefficient nodes, and the Fourier, phase and coefficient-walk factors.

    Parameters
    ----------
    config : FourierConfig
    times : indexable of float
        Node times.
    origin_s : float
        Time of coefficient node 0.

    Attributes
    ----------
    guess : tuple or None
        ``(first node k0, phase (n, 2), coefficients (J, dim) from coefficient node j0)``
        of a window, from :meth:`fit_guess`; the initial values of its variables.
    """

    name = "fourier"

    def __init__(self, config: FourierConfig, times, origin_s: float = 0.0) -> None:
        self.config = config
        self.times = times
        self.origin_s = float(origin_s)
        self.harmonics = config.harmonics
        self.dimension = coefficient_dimension(config.harmonics)
        q_sig, v_sig = config.sigmas()
        self.noise = gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([q_sig, v_sig]))
        self.guess: tuple | None = None

    # ------------------------------------------------------------------ layout
    def slot(self, k: int) -> tuple[int, float]:
        """Coefficient interval ``j`` of node k and the interpolation weight of ``C(j+1)``."""
        x = (float(self.times[k]) - self.origin_s) / self.config.node_spacing_s
        j = max(0, int(np.floor(x + 1e-9)))
        return j, float(np.clip(x - j, 0.0, 1.0))

    # ------------------------------------------------------------------ variables
    def variables(self, k: int, values, first: bool = False) -> dict:
        out = {}
        j, _ = self.slot(k)
        previous = values is not None and k > 0 and values.exists(keys.P(k - 1))
        if self.guess is not None and self.guess[0] <= k < self.guess[0] + self.guess[1].shape[0]:
            out[keys.P(k)] = self.guess[1][k - self.guess[0]].copy()
        elif previous:
            phi, omega = values.atVector(keys.P(k - 1))
            out[keys.P(k)] = np.array([phi + omega * float(self.times[k] - self.times[k - 1]), omega])
        else:
            out[keys.P(k)] = np.array([0.0, 2 * np.pi * self.config.frequency_hz])
        new = [j, j + 1] if first else list(range(self.slot(k - 1)[0] + 2, j + 2))
        for i in new:
            out[keys.C(i)] = self._coefficients_guess(i, k, values)
        return out

    def _coefficients_guess(self, i: int, k: int, values) -> np.ndarray:
        if self.guess is not None:
            j0, C = self.guess[2], self.guess[3]
            if 0 <= i - j0 < C.shape[0]:
                return C[i - j0].copy()
        if values is not None and i > 0 and values.exists(keys.C(i - 1)):
            return values.atVector(keys.C(i - 1)).copy()
        c = np.zeros((basis_size(self.harmonics), N_DOF))
        if values is not None and values.exists(keys.Q(k)):
            c[0] = values.atVector(keys.Q(k))
        return c.reshape(-1)

    # ------------------------------------------------------------------ factors
    def node(self, k: int, values) -> Bundle:
        j, w = self.slot(k)
        return Bundle(residuals=[FourierResidual(k, j, w, self.harmonics, self.noise)])

    def transition(self, k: int, values) -> Bundle:
        cfg = self.config
        dt = float(self.times[k + 1] - self.times[k])
        out = Bundle(factors=[phase_factor(k, dt, cfg.phase_sigma, cfg.frequency_walk_sigma)])
        j0, j1 = self.slot(k)[0], self.slot(k + 1)[0]
        for j in range(j0 + 1, j1 + 1):
            out.factors.append(
                coefficient_random_walk(j, cfg.node_spacing_s, self.harmonics, cfg.coefficient_walk_sigma)
            )
        return out

    def anchor(self, k0: int, values) -> Bundle:
        """The walk of the window's first coefficient interval, a weak prior on its first
        coefficients, and the phase gauge.

        The phase origin is arbitrary (the coefficients absorb a shift); the frequency
        gets a weak pull to its initial value.
        """
        cfg = self.config
        j, _ = self.slot(k0)
        omega = 2 * np.pi * cfg.frequency_hz
        if self.guess is not None and self.guess[0] == k0:
            omega = float(self.guess[1][0, 1])
        elif values is not None and values.exists(keys.P(k0)):
            omega = float(values.atVector(keys.P(k0))[1])
        coefficients = self._coefficients_guess(j, k0, values)
        if values is not None and values.exists(keys.C(j)):
            coefficients = values.atVector(keys.C(j))
        return Bundle(
            factors=[
                coefficient_random_walk(j, cfg.node_spacing_s, self.harmonics, cfg.coefficient_walk_sigma),
                vector_prior(keys.C(j), coefficients, cfg.coefficient_prior_sigma),
                vector_prior(keys.P(k0), np.array([0.0, omega]), np.array([1e-3, 2.0])),
            ]
        )

    # ------------------------------------------------------------------ initial series
    def fit_guess(self, k0: int, q: np.ndarray, v: np.ndarray) -> None:
        """Initial phase and coefficients of the window starting at node k0 from a trajectory.

        Frequency from the hips' spectrum, phase ``ω (t − t₀)``, then the coefficients
        in closed form given the phase: with q and q̇ fixed they enter linearly and each
        DoF separately, a small banded least-squares problem with the coefficient walk
        as its regulariser.
        """
        cfg = self.config
        n = q.shape[0]
        t = np.array([float(self.times[k]) for k in range(k0, k0 + n)])
        omega = gait_frequency(t, q) or 2 * np.pi * cfg.frequency_hz
        phase = np.column_stack([omega * (t - t[0]), np.full(n, omega)])
        slots = [self.slot(k) for k in range(k0, k0 + n)]
        j0 = slots[0][0]
        J = slots[-1][0] + 2 - j0
        nb = basis_size(self.harmonics)
        Aq = np.zeros((n, nb * J))
        Av = np.zeros((n, nb * J))
        b0 = fourier_basis(phase[:, 0], self.harmonics)
        b1 = fourier_basis(phase[:, 0], self.harmonics, 1)
        for i, (j, w) in enumerate(slots):
            a = (j - j0) * nb
            Aq[i, a : a + nb] = (1 - w) * b0[i]
            Aq[i, a + nb : a + 2 * nb] = w * b0[i]
            Av[i, a : a + nb] = (1 - w) * omega * b1[i]
            Av[i, a + nb : a + 2 * nb] = w * omega * b1[i]
        f2 = cfg.velocity_factor**2
        data = Aq.T @ Aq + Av.T @ Av / f2
        walk = np.zeros((nb * J, nb * J))
        for j in range(J - 1):
            D = np.zeros((nb, nb * J))
            D[:, j * nb : (j + 1) * nb] = -np.eye(nb)
            D[:, (j + 1) * nb : (j + 2) * nb] = np.eye(nb)
            walk += D.T @ D / (cfg.coefficient_walk_sigma**2 * cfg.node_spacing_s)
        ridge = 1e-9 * np.eye(nb * J)
        q_sigmas, _ = cfg.sigmas()
        C = np.empty((J, nb, N_DOF))
        for sigma in np.unique(q_sigmas):
            dofs = np.flatnonzero(q_sigmas == sigma)
            lhs = data / sigma**2 + walk + ridge
            rhs = (Aq.T @ q[:, dofs] + Av.T @ v[:, dofs] / f2) / sigma**2
            C[:, :, dofs] = np.linalg.solve(lhs, rhs).reshape(J, nb, dofs.size)
        self.guess = (k0, phase, j0, C.reshape(J, nb * N_DOF))

    def series(self, values, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """q and q̇ of the series in ``values`` at nodes ``[k0, k1)``, each (n, 18)."""
        nb = basis_size(self.harmonics)
        q = np.empty((k1 - k0, N_DOF))
        v = np.empty((k1 - k0, N_DOF))
        for i, k in enumerate(range(k0, k1)):
            j, w = self.slot(k)
            c = ((1 - w) * values.atVector(keys.C(j)) + w * values.atVector(keys.C(j + 1))).reshape(nb, N_DOF)
            phi, omega = values.atVector(keys.P(k))
            q[i] = evaluate_series(c, phi, self.harmonics)
            v[i] = omega * evaluate_series(c, phi, self.harmonics, 1)
        return q, v
