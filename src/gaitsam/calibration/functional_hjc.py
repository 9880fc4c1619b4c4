"""Functional hip joint centre from a hip movement with the knee straight.

The subject stands on one leg and moves the other from the hip (flexion–extension and
abduction–adduction, a star or circles of ±20–30°), knee locked straight, foot relaxed.
The heel unit then moves on a sphere about the hip centre in the pelvis frame: its
position ``x_k`` in the sacrum unit's frame satisfies ``|x_k − c| = r``.  The centre
comes from the linear (algebraic) sphere fit ``|x|² = 2 x·c + (r² − |c|²)``, refined by
geometric least squares with a soft-L1 loss (a mismatched flip is one outlier); frames
whose residual stays far above the rest are left out.

Only the unit's *position* is used.  Its orientation would pin the centre too (the pivot
formulation of Ehrig et al. 2006), but it turns with the ankle, and a 1° ankle wobble
swings a point 0.9 m away by 16 mm; the position moves by the ankle's 9 cm lever only.

The sphere is seen over a cap of ±25° or so, which fixes the centre well across the leg
and less well along it.  The error along the leg matters little: the femur length is then
measured from this centre to the knee landmarks, so the knee stays where the landmarks put
it.  A knee that bends during the movement changes the radius and is the main error; a
residual above :data:`MAX_RESIDUAL_M`, or too small a range of motion, is refused.

References
----------
Ehrig, Taylor, Duda & Heller, "A survey of formal methods for determining the centre of
rotation of ball joints", J. Biomech. 39:2798–2809, 2006.
Gamage & Lasenby, "New least squares solutions for estimating the average centre of
rotation and the axis of rotation", J. Biomech. 35:87–93, 2002.
Newey & West, "A simple, positive semi-definite, heteroskedasticity and autocorrelation
consistent covariance matrix", Econometrica 55:703–708, 1987.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from gaitsam.calibration import CalibrationError

MAX_RESIDUAL_M = 0.010
"""RMS distance of the heel unit from the fitted sphere."""
MIN_RANGE_DEG = 15.0
"""The leg must swing at least this far (largest angle from its mean direction)."""


def fit_sphere(x: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Centre, radius and per-point residual of the sphere through points ``x`` (N, 3)."""
    A = np.column_stack([2.0 * x, np.ones(len(x))])
    sol, *_ = np.linalg.lstsq(A, np.sum(x**2, axis=1), rcond=None)
    c0 = sol[:3]
    r0 = float(np.sqrt(max(sol[3] + c0 @ c0, 1e-12)))

    def residual(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - p[:3], axis=1) - p[3]

    fit = least_squares(residual, np.r_[c0, r0], loss="soft_l1", f_scale=0.005)
    return fit.x[:3], float(fit.x[3]), residual(fit.x)


def _autocorrelation(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=float) - np.mean(r)
    var = float(r @ r)
    if var <= 0.0:
        return np.r_[1.0, np.zeros(r.size - 1)]
    spectrum = np.fft.rfft(r, 2 * r.size)
    return np.fft.irfft(spectrum * np.conj(spectrum))[: r.size] / var


def correlation_lags(r: np.ndarray, *, threshold: float = 0.05) -> int:
    """The first lag at which the autocorrelation of ``r`` (in time order) falls below
    ``threshold``: how many successive frames share one error (at least 1, at most a quarter of them)."""
    n = np.asarray(r).size
    if n < 8:
        return 1
    below = np.flatnonzero(_autocorrelation(r)[1 : n // 4] < threshold)
    return int(below[0] + 1) if below.size else max(1, n // 4)


def sphere_fit_covariance(x: np.ndarray, centre: np.ndarray, radius: float, *, lags: int | None = None) -> np.ndarray:
    """Covariance (4, 4) of the sphere fit's ``(centre, radius)`` at the solution, from points
    ``x`` (N, 3) in time order.

    ``r_k = |x_k − c| − ρ`` has the Jacobian ``J_k = [−u_kᵀ, −1]`` (``u_k`` the unit vector from
    the centre).  With ``A = JᵀJ`` and the scores ``s_k = J_kᵀ r_k``, the covariance is
    ``A⁻¹ B A⁻¹`` with ``B = Σ_|l|≤L w_l Σ_k s_k s_{k+l}ᵀ`` (Bartlett weights
    ``w_l = 1 − |l|/(L+1)``); ``L`` the residuals' correlation length (:func:`correlation_lags`)
    unless given.  The fit's own 4 parameters absorb part of the residuals, so ``B`` is scaled by
    ``n/(n − 4)`` with ``n = N/τ`` the independent samples (``τ = 1 + 2 Σ w_l ρ_l``, the residuals'
    integrated autocorrelation); with white residuals (``L = 0``) this is ``σ̂² A⁻¹ N/(N − 4)``.
    """
    x = np.asarray(x, dtype=float)
    d = x - centre
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    r = np.linalg.norm(d, axis=1) - radius
    J = np.column_stack([-u, -np.ones(len(x))])
    A_inv = np.linalg.inv(J.T @ J)
    if lags is None:
        lags = correlation_lags(r)
    rho = _autocorrelation(r)
    s = J * r[:, None]
    B = s.T @ s
    tau = 1.0
    for lag in range(1, min(lags, len(x) - 1) + 1):
        w = 1.0 - lag / (lags + 1.0)
        G = s[:-lag].T @ s[lag:]
        B += w * (G + G.T)
        tau += 2.0 * w * rho[lag]
    n = len(x) / max(tau, 1.0)
    return (n / (n - 4.0) if n > 8.0 else 2.0) * A_inv @ B @ A_inv


@dataclass
class FunctionalHipCentre:
    """Estimate one hip joint centre in the sacrum unit's frame.

    Parameters
    ----------
    min_range_deg : float
    max_residual_m : float

    Attributes
    ----------
    hip_centre_ : (3,) array
        Hip joint centre in the sacrum unit's frame (m).
    covariance_ : (3, 3) array
        The centre's covariance from the fit itself (m², :func:`sphere_fit_covariance`).
    radius_ : float
        Distance from the hip centre to the heel unit (m).
    residual_rms_ : float
    report_ : dict
    """

    min_range_deg: float = MIN_RANGE_DEG
    max_residual_m: float = MAX_RESIDUAL_M

    def estimate(self, sacrum_p_heel: np.ndarray, *, side: str = "") -> FunctionalHipCentre:
        """From the heel unit's positions in the sacrum unit's frame, (N, 3)."""
        x = np.asarray(sacrum_p_heel, dtype=float)
        what = f"functional hip centre {side}".strip()
        if x.ndim != 2 or x.shape[0] < 50:
            raise CalibrationError(
                f"{what}: only {0 if x.ndim != 2 else x.shape[0]} frames see both the sacrum and the heel unit; "
                "record 15–20 s of hip movement with both in view"
            )
        keep = np.ones(x.shape[0], dtype=bool)
        for _ in range(3):
            centre, radius, _ = fit_sphere(x[keep])
            r = np.linalg.norm(x - centre, axis=1) - radius
            new_keep = np.abs(r) <= max(4.0 * np.median(np.abs(r)), 0.003)
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        directions = (x[keep] - centre) / np.linalg.norm(x[keep] - centre, axis=1, keepdims=True)
        mean = directions.mean(axis=0)
        mean /= np.linalg.norm(mean)
        swing = float(np.rad2deg(np.max(np.arccos(np.clip(directions @ mean, -1.0, 1.0)))))
        if swing < self.min_range_deg:
            raise CalibrationError(
                f"{what}: the leg swung only {swing:.0f} deg about the hip (need {self.min_range_deg:.0f}): move it "
                "through ±20–30 deg of flexion–extension and abduction–adduction, knee straight"
            )
        residual = float(np.sqrt(np.mean(r[keep] ** 2)))
        if residual > self.max_residual_m:
            raise CalibrationError(
                f"{what}: the heel unit does not stay on a sphere about the hip (residual {1000 * residual:.0f} mm "
                f"RMS, more than {1000 * self.max_residual_m:.0f} mm): keep the knee locked straight while moving the "
                "leg from the hip, and check that the recording is the hip movement"
            )
        self.hip_centre_ = centre
        self.radius_ = radius
        self.residual_rms_ = residual
        lags = correlation_lags(r[keep])
        self.covariance_ = sphere_fit_covariance(x[keep], centre, radius, lags=lags)[:3, :3]
        self.report_ = {
            "frames": int(keep.sum()),
            "frames_left_out": int((~keep).sum()),
            "residual_rms_mm": 1000 * residual,
            "swing_deg": swing,
            "hip_to_heel_unit_m": radius,
            "residual_correlation_frames": lags,
            "centre_std_mm": (1000 * np.sqrt(np.diag(self.covariance_))).tolist(),
            "centre_covariance_m2": self.covariance_.tolist(),
        }
        return self
