"""The EKF's process-model interface and its update (Eq. 4, 8).

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C.  A :class:`ProcessModel`
says how a filter's state maps to (q, q̇, q̈, b_a) and evolves (Eq. 4–7); EKF-CA and
EKF-FS implement it.  :func:`kalman_update` is Eq. 8.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import scipy.linalg.blas
import scipy.linalg.lapack

from gaitsam.estimators.ekf_kernels import mirror_upper_triangle
from gaitsam.estimators.ekf_rows import Rows


# ============================================================================ update (Eq. 8)
@dataclass
class UpdateResult:
    nis: float
    dof: int
    ok: bool


def kalman_update(
    x: np.ndarray,
    P: np.ndarray,
    PHt: np.ndarray,
    HPHt: np.ndarray,
    innovation: np.ndarray,
    variance: np.ndarray,
    *,
    joseph: bool = True,
    inverse_factor: bool = False,
) -> UpdateResult:
    """EKF update of Eq. 8 in place, from ``PHt = P Hᵀ`` (n×m) and ``HPHt = H P Hᵀ`` (m×m).

    S = HPHᵀ + R = L Lᵀ (Cholesky), W = L⁻¹ (PHᵀ)ᵀ, K = PHᵀS⁻¹ = Wᵀ L⁻¹, x += Kν.
    For this gain, Eq. 8's Joseph form ``KRKᵀ + (I − KH) P (I − KH)ᵀ`` equals
    ``P − PHᵀS⁻¹HP = P − WᵀW``: a symmetric rank-m downdate (``joseph=True``, one
    triangular solve and one symmetric product).  ``joseph=False`` takes the standard
    form ``(I − KH) P`` with its product, then symmetrises.

    ``inverse_factor=True`` forms W = L⁻¹ (PHᵀ)ᵀ as (L⁻¹)(PHᵀ)ᵀ, with L⁻¹ from one
    triangular inversion (LAPACK dtrtri, m×m): for EKF-FS's n = 172 the general product is
    faster than the triangular solve with n right-hand sides (OpenBLAS on one thread); for
    EKF-CA's n = 63 the two cost the same, and EKF-CA keeps the solve.  Both forms downdate
    one triangle of P with syrk and mirror it, so P stays symmetric to the bit (EKF-FS's
    innovation terms rely on it).  The same numbers up to rounding (at the paper's V_opt,
    EKF-CA's estimate is chaotic in that rounding: README, "EKF speed").

    Returns the normalised innovation squared ``νᵀ S⁻¹ ν`` (NIS) and its degrees of freedom.
    A numerically non-positive S leaves the state unchanged (``ok=False``).
    """
    n, m = P.shape[0], innovation.size
    S = HPHt
    S[_diagonal(m)] += variance
    # clean=1 zeroes the strict upper triangle, which dtrtri then leaves as it is.
    L, info = _dpotrf(S, lower=1, clean=int(inverse_factor), overwrite_a=1)
    if info != 0:
        return UpdateResult(nis=float("nan"), dof=m, ok=False)
    if inverse_factor:
        L_inv, info = _dtrtri(L, lower=1, overwrite_c=1)
        if info != 0:
            return UpdateResult(nis=float("nan"), dof=m, ok=False)
        W, w_nu = L_inv @ PHt.T, L_inv @ innovation
        x += W.T @ w_nu
        if joseph:
            _downdate(P, W)
        else:
            P -= (W.T @ L_inv) @ PHt.T  # K = PHᵀS⁻¹ = Wᵀ L⁻¹
            P[:] = 0.5 * (P + P.T)
        return UpdateResult(nis=float(w_nu @ w_nu), dof=m, ok=True)
    Z = np.empty((m, n + 1), order="F")
    Z[:, :n] = PHt.T
    Z[:, n] = innovation
    Z = _dtrsm(1.0, L, Z, lower=1, overwrite_b=1)
    W, w_nu = Z[:, :n], Z[:, n]
    x += W.T @ w_nu
    if joseph:
        _downdate(P, W)
    else:
        K = _dtrsm(1.0, L, W, lower=1, trans_a=1).T  # (L⁻ᵀ W)ᵀ = PHᵀS⁻¹
        P -= K @ PHt.T
        P[:] = 0.5 * (P + P.T)
    return UpdateResult(nis=float(w_nu @ w_nu), dof=m, ok=True)


def kalman_update_literal(
    x: np.ndarray, P: np.ndarray, H: np.ndarray, innovation: np.ndarray, variance: np.ndarray
) -> UpdateResult:
    """Eq. 8 as printed, with dense matrices: the check of :func:`kalman_update`.

    ``K = PHᵀS⁻¹``, ``x += Kν``, ``P = KRKᵀ + (I − KH) P (I − KH)ᵀ``: O(n³) per step
    (``update_form = "literal"``); the fast path must give the same estimate.
    """
    S = H @ P @ H.T + np.diag(variance)
    try:
        K = np.linalg.solve(S, H @ P).T
    except np.linalg.LinAlgError:
        return UpdateResult(nis=float("nan"), dof=innovation.size, ok=False)
    x += K @ innovation
    IKH = np.eye(P.shape[0]) - K @ H
    P[:] = K @ np.diag(variance) @ K.T + IKH @ P @ IKH.T
    return UpdateResult(nis=float(innovation @ np.linalg.solve(S, innovation)), dof=innovation.size, ok=True)


_dpotrf = scipy.linalg.lapack.dpotrf
_dtrsm = scipy.linalg.blas.dtrsm
_dsyrk = scipy.linalg.blas.dsyrk
_dtrtri = scipy.linalg.lapack.dtrtri


@functools.cache
def _diagonal(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.diag_indices(n)


def _downdate(P: np.ndarray, W: np.ndarray) -> None:
    """P ← P − WᵀW in place, on one triangle (BLAS syrk: half the products of a general one).

    P is symmetric, so Pᵀ is a Fortran-ordered view of the same memory that syrk updates in
    place; the other triangle is then mirrored (compiled).
    """
    _dsyrk(-1.0, W, 1.0, P.T, trans=1, lower=1, overwrite_c=1)
    mirror_upper_triangle(P)


# ============================================================================ process models
class ProcessModel(ABC):
    """How a filter's state maps to (q, q̇, q̈, b_a) and evolves (Eq. 4–7)."""

    n: int
    inverse_factor_update: bool = False
    """Whether :func:`kalman_update` uses ``inverse_factor`` (faster for a large state)."""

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

    def innovation_terms(self, P: np.ndarray, rows: Rows, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``P Hᵀ`` (n×m) and ``H P Hᵀ`` (m×m) for the rows; models with structure override it."""
        H = self.state_jacobian(rows, x, t)
        PHt = P @ H.T
        return PHt, H @ PHt

    @abstractmethod
    def q_covariance(self, x: np.ndarray, P: np.ndarray, t: float) -> np.ndarray:
        """Marginal covariance of q (18×18) at t."""

    @abstractmethod
    def normalise(self, x: np.ndarray) -> None:
        """Wrap what is an angle modulo 2π in place (a pose cannot tell θ from θ + 2π)."""
