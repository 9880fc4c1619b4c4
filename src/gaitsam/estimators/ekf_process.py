"""The EKF's process-model interface and its update (Eq. 4, 8).

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C.  A :class:`ProcessModel`
says how a filter's state maps to (q, q̇, q̈, b_a) and evolves (Eq. 4–7); EKF-CA and
EKF-FS implement it.  :func:`kalman_update` is Eq. 8.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.stats

from gaitsam.estimators.ekf_rows import Rows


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
