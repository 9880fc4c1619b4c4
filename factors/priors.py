"""Priors on the joint trajectory: linear ones as GTSAM linear factors, one hinge.

Linear residuals ``A·x − b`` over vector variables do not need Python in the
optimiser loop: they are ``JacobianFactor``s wrapped in ``LinearContainerFactor``s
linearised at zero, so that at any linearisation point x₀ GTSAM itself shifts the
right-hand side to ``b − A·x₀`` (3.5–6 µs against 23–49 µs for a CustomFactor,
ENGINEERING-NOTES).

- :func:`mean_angle_prior`: the paper's c1 (Sec. II.C): joints 7–18 of q_k towards
  θ_M, with the relative variances R_θ = [1 1 1 10 1 10] of EKF-FS per leg.
- :func:`motion_prior`: white noise on acceleration between (q, q̇)_k and
  (q, q̇)_k+1, the smoother's form of the constant-velocity/acceleration state model
  (EKF-CA, Eq. 3–5).  With spectral density ``S`` per DoF and ``Δt`` the residual
  ``[q₁ − q₀ − Δt q̇₀; q̇₁ − q̇₀]`` has covariance ``S ⊗ [[Δt³/3, Δt²/2], [Δt²/2, Δt]]``
  (Barfoot, Tong, Särkkä, "Batch continuous-time trajectory estimation as exactly
  sparse Gaussian process regression", RSS 2014).
- :func:`knee_limit_factor`: a one-sided soft limit on knee extension (a hinge, so a
  small CustomFactor): pelvis and heel poses admit a hyperextended-knee branch.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

from gaitsam.conventions import COORDINATE_INDEX, N_DOF, THETA_M

from . import keys

KNEE_INDICES = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])


def linear_factor(
    terms: Sequence[tuple[int, np.ndarray]], b: np.ndarray, sqrt_information: np.ndarray
) -> gtsam.LinearContainerFactor:
    """The residual ``L·(Σ A_i x_i − b)`` as a nonlinear factor over vector variables.

    Parameters
    ----------
    terms : sequence of (key, A_i)
        Vector keys and their (m × n_i) blocks.
    b : (m,) array
    sqrt_information : (m, m) or (m,) array
        ``L`` with ``LᵀL = Σ⁻¹`` (a vector means a diagonal ``1/σ``).

    Notes
    -----
    The Python ``JacobianFactor`` constructor takes at most three keys, so the
    pre-whitened blocks go through ``GaussianConditional`` (ENGINEERING-NOTES).
    """
    L = np.asarray(sqrt_information, dtype=float)
    if L.ndim == 1:
        L = np.diag(L)
    b = np.asarray(b, dtype=float).reshape(-1)
    blocks = [(key, L @ np.asarray(A, dtype=float)) for key, A in terms]
    conditional = gtsam.GaussianConditional(blocks, 1, L @ b, gtsam.noiseModel.Unit.Create(b.size))
    jacobian = gtsam.JacobianFactor(conditional)
    origin = gtsam.Values()
    for key, A in terms:
        origin.insert(key, np.zeros(np.asarray(A).shape[1]))
    return gtsam.LinearContainerFactor(jacobian, origin)


def mean_angle_sigmas(
    sigma: float, relative_variances, node_rate_hz: float, reference_rate_hz: float = 60.0
) -> np.ndarray:
    """Per-node σ (18,) of the c1 prior, ``inf`` where there is no pull.

    ``σ_i = σ · √R_θ,i · √(node_rate / reference_rate)``: c1 is a prior per node, so
    its information per second grows with the node rate.  Scaling it keeps the pull
    the same whatever the node layout: ``sigma`` is the per-node value at
    ``reference_rate_hz`` (one node per 60 Hz capture).  Without it, a node per
    camera frame (about 118 Hz with two cameras) doubled c1's weight, which was
    worth 0.2° of mean RMSD on paper2021 seed 1 (3.38° → 3.16°), a gain first
    credited to the node times.
    """
    rel = np.asarray(relative_variances, dtype=float).reshape(-1)
    if rel.size != 6:
        raise ValueError(f"mean_angle_relative_variances must have 6 values (one leg), got {rel.size}")
    if not (node_rate_hz > 0 and reference_rate_hz > 0):
        raise ValueError(f"node and reference rates must be positive, got {node_rate_hz!r} and {reference_rate_hz!r}")
    out = np.full(N_DOF, np.inf)
    out[6:] = sigma * np.sqrt(np.tile(rel, 2)) * np.sqrt(node_rate_hz / reference_rate_hz)
    return out


def mean_angle_prior(k: int, sigmas: np.ndarray, theta_m: np.ndarray = THETA_M) -> gtsam.LinearContainerFactor:
    """Paper c1: leg joints of q_k towards θ_M; ``sigmas`` (18,) with ``inf`` for no pull."""
    sigmas = np.asarray(sigmas, dtype=float)
    rows = np.flatnonzero(np.isfinite(sigmas))
    A = np.zeros((rows.size, N_DOF))
    A[np.arange(rows.size), rows] = 1.0
    return linear_factor([(keys.Q(k), A)], np.asarray(theta_m)[rows], 1.0 / sigmas[rows])


def motion_prior_sqrt_information(dt: float, spectral_density: np.ndarray) -> np.ndarray:
    """``L`` (36×36) of the white-noise-on-acceleration residual for one interval."""
    S = np.asarray(spectral_density, dtype=float).reshape(-1)
    n = S.size
    Qc = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
    # Inverse of the 2×2 block: 12/dt³ · [[1, −dt/2], [−dt/2, dt²/3]]; Cholesky per DoF.
    L2 = np.linalg.cholesky(np.linalg.inv(Qc)).T  # upper, L2ᵀL2 = Qc⁻¹
    L = np.zeros((2 * n, 2 * n))
    s = 1.0 / np.sqrt(S)
    idx = np.arange(n)
    L[idx, idx] = L2[0, 0] * s
    L[idx, n + idx] = L2[0, 1] * s
    L[n + idx, n + idx] = L2[1, 1] * s
    return L


def motion_prior(k: int, dt: float, spectral_density: np.ndarray) -> gtsam.LinearContainerFactor:
    """White-noise-on-acceleration prior between (q, q̇)_k and (q, q̇)_k+1."""
    n = N_DOF
    I, Z = np.eye(n), np.zeros((n, n))
    terms = [
        (keys.Q(k), np.vstack([-I, Z])),
        (keys.V(k), np.vstack([-dt * I, -I])),
        (keys.Q(k + 1), np.vstack([I, Z])),
        (keys.V(k + 1), np.vstack([Z, I])),
    ]
    return linear_factor(terms, np.zeros(2 * n), motion_prior_sqrt_information(dt, spectral_density))


def vector_prior(key: int, mean: np.ndarray, sigmas: np.ndarray | float) -> gtsam.LinearContainerFactor:
    """A Gaussian prior on a vector variable (weak anchors for the first node)."""
    mean = np.asarray(mean, dtype=float).reshape(-1)
    sig = np.broadcast_to(np.asarray(sigmas, dtype=float), mean.shape)
    return linear_factor([(key, np.eye(mean.size))], mean, 1.0 / sig)


def knee_limit_error(q: np.ndarray, limit: float, want_jacobian: bool = False):
    """Hinge ``max(q_knee − limit, 0)`` for both knees (OpenSim sign: extension is +)."""
    over = q[KNEE_INDICES] - limit
    active = over > 0
    e = np.where(active, over, 0.0)
    if not want_jacobian:
        return e, None
    H = np.zeros((2, N_DOF))
    H[np.arange(2), KNEE_INDICES] = active.astype(float)
    return e, H


def knee_limit_factor(k: int, limit: float, sigma: float) -> gtsam.CustomFactor:
    """Soft one-sided limit on knee extension at node k (OpenSim knee_angle ≤ ``limit``)."""

    def error_function(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        e, jac = knee_limit_error(values.atVector(this.keys()[0]), limit, H is not None)
        if H is not None:
            H[0] = jac
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2, sigma), [keys.Q(k)], error_function)
