"""The Fourier series of the gait cycle: the one basis every part of gaitsam uses.

A joint trajectory over the gait phase φ is (paper Eq. 6, with φ = ω t there)

    θ(φ) = a₀ + Σₙ aₙ cos(nφ) + bₙ sin(nφ),    n = 1 … N_H,

and its coefficients are stored harmonic-major, ``[a₀, a₁, b₁, a₂, b₂, …, a_H, b_H]``:
the columns of :func:`fourier_basis`.  The simulator's gait-cycle templates, the
Fourier factor of the smoothers, EKF-FS, the harmonic selection (Eq. 10) and the
report's Fourier figures all use these functions, so a coefficient vector means the
same thing everywhere.

Derivatives in φ come from ``dʳ/dφʳ cos(nφ) = nʳ cos(nφ + rπ/2)`` (and likewise for
sin); derivatives in time or frequency follow by the chain rule from φ = ω t:
``∂/∂t = ω ∂/∂φ`` and ``∂/∂ω = t ∂/∂φ``.
"""

from __future__ import annotations

import numpy as np


def basis_size(harmonics: int) -> int:
    """Number of basis functions: ``1 + 2 N_H``."""
    if int(harmonics) != harmonics or harmonics < 0:
        raise ValueError(f"the number of harmonics must be a non-negative integer, got {harmonics!r}")
    return 1 + 2 * int(harmonics)


def fourier_basis(phase, harmonics: int, order: int = 0) -> np.ndarray:
    """The basis ``[1, cos φ, sin φ, …, cos Hφ, sin Hφ]`` differentiated ``order`` times in φ.

    Parameters
    ----------
    phase : float or (N,) array
        Gait phase φ (rad).
    harmonics : int
        N_H.
    order : int
        Derivative order in φ (0 for the values).

    Returns
    -------
    (1 + 2 N_H,) array for a scalar phase, else (N, 1 + 2 N_H).
    """
    scalar = np.ndim(phase) == 0
    phi = np.asarray(phase, dtype=float).reshape(-1)
    if order < 0:
        raise ValueError(f"derivative order must be non-negative, got {order}")
    n = np.arange(1, basis_size(harmonics) // 2 + 1, dtype=float)
    arg = np.outer(phi, n) + order * np.pi / 2.0
    scale = n**order
    out = np.empty((phi.size, 1 + 2 * n.size))
    out[:, 0] = 1.0 if order == 0 else 0.0
    out[:, 1::2] = scale * np.cos(arg)
    out[:, 2::2] = scale * np.sin(arg)
    return out[0] if scalar else out


def fourier_basis_derivatives(phase, harmonics: int, max_order: int = 2) -> np.ndarray:
    """:func:`fourier_basis` of orders 0 … ``max_order`` stacked: (max_order + 1, …)."""
    return np.stack([fourier_basis(phase, harmonics, r) for r in range(max_order + 1)])


def design_matrix(t, omega: float, harmonics: int, t0: float = 0.0) -> np.ndarray:
    """The basis at times ``t`` for a constant pulsation ``omega`` (rad/s): φ = ω (t − t₀)."""
    return fourier_basis(float(omega) * (np.asarray(t, dtype=float) - t0), harmonics)


def evaluate_series(coefficients: np.ndarray, phase, harmonics: int, order: int = 0) -> np.ndarray:
    """``dʳθ/dφʳ`` of a series with ``coefficients`` (1 + 2 N_H, m) at ``phase``: (N, m) or (m,)."""
    c = np.asarray(coefficients, dtype=float)
    if c.shape[0] != basis_size(harmonics):
        raise ValueError(f"coefficients have {c.shape[0]} rows; {basis_size(harmonics)} expected for N_H = {harmonics}")
    return fourier_basis(phase, harmonics, order) @ c


def fit_series(phase, values: np.ndarray, harmonics: int, ridge: float = 0.0) -> np.ndarray:
    """Least-squares coefficients (1 + 2 N_H, m) of ``values`` (N, m) sampled at ``phase`` (N,).

    ``ridge`` adds ``ridge · I`` to the normal equations (for short or gappy samples
    that do not span a cycle).
    """
    B = fourier_basis(np.asarray(phase, dtype=float).reshape(-1), harmonics)
    y = np.asarray(values, dtype=float)
    if y.shape[0] != B.shape[0]:
        raise ValueError(f"{y.shape[0]} values for {B.shape[0]} phases")
    if ridge > 0:
        return np.linalg.solve(B.T @ B + ridge * np.eye(B.shape[1]), B.T @ y)
    coef, *_ = np.linalg.lstsq(B, y, rcond=None)
    return coef


__all__ = [
    "basis_size",
    "design_matrix",
    "evaluate_series",
    "fit_series",
    "fourier_basis",
    "fourier_basis_derivatives",
]
