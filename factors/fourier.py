"""Fourier periodicity: q_k tied to a slowly varying Fourier series of the gait phase.

The smoother's form of EKF-FS (paper Eq. 6–7, N_H = 4):

    q(t) ≈ a₀ + Σₙ aₙ cos(n φ(t)) + bₙ sin(n φ(t)),     q̇(t) ≈ ω(t) · ∂q/∂φ

with three changes that keep it valid when cadence drifts:

- the phase is a variable ``P(k) = [φ_k, ω_k]`` per node, integrated from the
  frequency: ``φ_k+1 = φ_k + Δt ω_k`` and ``ω`` a random walk (:func:`phase_factor`);
  the paper's fixed ``ω t`` is the special case of zero process noise;
- the coefficients ``c = [a₀, a₁, b₁, …, a_H, b_H]`` (18 each) live at coefficient
  nodes ``C(j)`` spaced by a few strides, linearly interpolated in time between
  ``C(j)`` and ``C(j+1)``, with a random walk between consecutive nodes
  (:func:`coefficient_random_walk`);
- the series ties both q_k and q̇_k (:func:`fourier_factor`), so the joint velocities
  are defined without a separate motion prior.

The Fourier factor is nonlinear in φ and ω only; its Jacobians are analytic:
``∂r/∂c = −w (β(φ)ᵀ ⊗ I₁₈)`` for interpolation weight ``w`` and
``∂r_q/∂φ = −β'(φ)·c``, ``∂r_v/∂φ = −ω β''(φ)·c``, ``∂r_v/∂ω = −β'(φ)·c``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from gaitsam.conventions import N_DOF
from gaitsam.series import basis_size, evaluate_series, fit_series, fourier_basis_derivatives

from . import keys
from .priors import linear_factor


def coefficient_dimension(harmonics: int) -> int:
    """Size of one coefficient vector: ``18 · (1 + 2 N_H)``."""
    return N_DOF * (1 + 2 * harmonics)


def basis(phase: float, harmonics: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``β(φ)`` (:func:`gaitsam.series.fourier_basis`) and its first two φ-derivatives."""
    b = fourier_basis_derivatives(float(phase), harmonics, 2)
    return b[0], b[1], b[2]


def series(coefficients: np.ndarray, phase: float, harmonics: int) -> np.ndarray:
    """q of the series with ``coefficients`` (18·(1+2H),) at ``phase``."""
    return evaluate_series(np.asarray(coefficients).reshape(basis_size(harmonics), N_DOF), float(phase), harmonics)


def fit_coefficients(q: np.ndarray, phase: np.ndarray, harmonics: int, ridge: float = 1e-6) -> np.ndarray:
    """Least-squares coefficients of a trajectory ``q`` (N, 18) at phases ``phase`` (N,)."""
    return fit_series(phase, q, harmonics, ridge=ridge).reshape(-1)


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
    b0, b1, b2 = basis(phi, harmonics)
    nb = b0.size
    c = ((1.0 - weight) * np.asarray(c0) + weight * np.asarray(c1)).reshape(nb, N_DOF)
    dq_dphi = b1 @ c
    e = np.concatenate([np.asarray(q) - b0 @ c, np.asarray(v) - omega * dq_dphi])
    if not want_jacobians:
        return e, None
    I = np.eye(N_DOF)
    Bq = np.kron(b0[None, :], I)  # ∂q_F/∂c, c stacked harmonic-major
    Bv = omega * np.kron(b1[None, :], I)
    Bc = -np.vstack([Bq, Bv])
    H_q = np.vstack([I, np.zeros((N_DOF, N_DOF))])
    H_v = np.vstack([np.zeros((N_DOF, N_DOF)), I])
    H_p = np.zeros((2 * N_DOF, 2))
    H_p[:N_DOF, 0] = -dq_dphi
    H_p[N_DOF:, 0] = -omega * (b2 @ c)
    H_p[N_DOF:, 1] = -dq_dphi
    return e, [H_q, H_v, (1.0 - weight) * Bc, weight * Bc, H_p]


def fourier_factor(
    k: int,
    j: int,
    weight: float,
    harmonics: int,
    q_sigmas: np.ndarray,
    v_sigmas: np.ndarray,
) -> gtsam.CustomFactor:
    """Tie (q_k, q̇_k) to the series at coefficient nodes j, j+1 (weight of j+1: ``weight``)."""
    factor_keys = [keys.Q(k), keys.V(k), keys.C(j), keys.C(j + 1), keys.P(k)]
    sigmas = np.concatenate([np.broadcast_to(q_sigmas, (N_DOF,)), np.broadcast_to(v_sigmas, (N_DOF,))])
    noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)

    def error_function(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        e, jac = fourier_error(
            values.atVector(factor_keys[0]),
            values.atVector(factor_keys[1]),
            values.atVector(factor_keys[2]),
            values.atVector(factor_keys[3]),
            values.atVector(factor_keys[4]),
            weight,
            harmonics,
            H is not None,
        )
        if H is not None:
            for i, block in enumerate(jac):
                H[i] = block
        return e

    return gtsam.CustomFactor(noise, factor_keys, error_function)


def phase_factor(k: int, dt: float, phase_sigma: float, frequency_sigma: float):
    """``[φ_k+1 − φ_k − Δt ω_k; ω_k+1 − ω_k]`` with random-walk noise (linear)."""
    A0 = -np.array([[1.0, dt], [0.0, 1.0]])
    A1 = np.eye(2)
    sqrt_info = 1.0 / (np.array([phase_sigma, frequency_sigma]) * np.sqrt(max(dt, 1e-9)))
    return linear_factor([(keys.P(k), A0), (keys.P(k + 1), A1)], np.zeros(2), sqrt_info)


def coefficient_random_walk(j: int, dt: float, harmonics: int, sigma: float):
    """Random walk ``C(j+1) − C(j) ~ N(0, σ² Δt)`` between coefficient nodes (linear)."""
    n = coefficient_dimension(harmonics)
    sqrt_info = np.full(n, 1.0 / (sigma * np.sqrt(max(dt, 1e-9))))
    return linear_factor([(keys.C(j), -np.eye(n)), (keys.C(j + 1), np.eye(n))], np.zeros(n), sqrt_info)


def series_prior_factor(
    k: int, q_series: np.ndarray, v_series: np.ndarray, q_sigmas: np.ndarray, v_sigmas: np.ndarray
) -> gtsam.LinearContainerFactor:
    """The Fourier factor with the series held fixed: a linear prior on (q_k, q̇_k).

    Used by block-coordinate smoothing, which alternates between the trajectory
    (this factor) and the series (coefficients and phase, with q fixed), so that the
    162-dimensional coefficients never enter the trajectory's elimination.
    """
    n = N_DOF
    I, Z = np.eye(n), np.zeros((n, n))
    sig = np.concatenate([np.broadcast_to(q_sigmas, (n,)), np.broadcast_to(v_sigmas, (n,))])
    return linear_factor(
        [(keys.Q(k), np.vstack([I, Z])), (keys.V(k), np.vstack([Z, I]))],
        np.concatenate([q_series, v_series]),
        1.0 / sig,
    )


def phase_error(
    q: np.ndarray, v: np.ndarray, coefficients: np.ndarray, phase_frequency: np.ndarray, harmonics: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fourier_error` with q, q̇ and the (interpolated) coefficients fixed: residual and ∂/∂[φ, ω]."""
    e, jac = fourier_error(q, v, coefficients, coefficients, phase_frequency, 0.0, harmonics, True)
    return e, jac[4]


def phase_only_factor(
    k: int, q: np.ndarray, v: np.ndarray, coefficients: np.ndarray, harmonics: int, sigmas: np.ndarray
) -> gtsam.CustomFactor:
    """Fourier residual of node k as a function of its phase and frequency only."""
    q, v, coefficients = np.asarray(q), np.asarray(v), np.asarray(coefficients)

    def error_function(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        e, J = phase_error(q, v, coefficients, values.atVector(this.keys()[0]), harmonics)
        if H is not None:
            H[0] = J
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(sigmas), [keys.P(k)], error_function)
