"""Harmonic selection for the EKF-FS (paper Eq. 10, Fig. 5).

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.D: before choosing N_H, fit
``θ_j(t) = a_j0 + Σ_{n=1..N_H} a_jn cos(nωt) + b_jn sin(nωt)`` to reference joint
trajectories for several N_H, with one pulsation ω ≥ 0 shared by all joints, and
look at the error of the angles and of the series' analytic velocities and
accelerations (the EKF-FS feeds the IMU predictions with them).

For a fixed ω the problem is linear least squares in the coefficients; ω is found by
a grid over plausible stride pulsations followed by a bounded 1-D refinement, so the
fit is the global optimum of Eq. 10 within the grid's resolution.  The reference is
given as arrays; nothing here reads a session.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar
from threadpoolctl import threadpool_limits

from gaitsam.conventions import COORDINATE_NAMES, N_DOF, ROTATION_INDICES, TRANSLATION_INDICES
from gaitsam.series import design_matrix, evaluate_series

STRIDE_FREQUENCY_RANGE_HZ = (0.4, 1.6)
"""Stride frequencies searched for ω (Hz)."""


@dataclass
class FourierFit:
    """Eq. 10's solution for one N_H.

    Attributes
    ----------
    n_harmonics : int
    omega : float
        Common pulsation (rad/s).
    coefficients : (1 + 2 N_H, 18) array
        a_0, a_1, b_1, …, a_NH, b_NH: the order of :mod:`gaitsam.series` (and of EKF-FS's state).
    t0 : float
        Time origin of the series.
    """

    n_harmonics: int
    omega: float
    coefficients: np.ndarray
    t0: float

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """θ, θ̇, θ̈ of the series at times t, each (N, 18) (φ = ω (t − t₀), d/dt = ω d/dφ)."""
        phase = self.omega * (np.asarray(t, dtype=float) - self.t0)
        C, H, w = self.coefficients, self.n_harmonics, self.omega
        return (
            evaluate_series(C, phase, H),
            w * evaluate_series(C, phase, H, 1),
            w**2 * evaluate_series(C, phase, H, 2),
        )


def _residual(t: np.ndarray, q: np.ndarray, omega: float, n_harmonics: int) -> float:
    A = design_matrix(t, omega, n_harmonics)
    coef, *_ = np.linalg.lstsq(A, q, rcond=None)
    return float(np.sum((A @ coef - q) ** 2))


def fit_fourier_series(
    t: np.ndarray,
    q: np.ndarray,
    n_harmonics: int,
    *,
    frequency_range_hz: tuple[float, float] = STRIDE_FREQUENCY_RANGE_HZ,
    weights: np.ndarray | None = None,
) -> FourierFit:
    """Solve Eq. 10: least-squares Fourier series of all joints with one common ω.

    Parameters
    ----------
    t : (N,) array
    q : (N, J) array
        Reference trajectories (SI).
    weights : (J,) array, optional
        Per-column weights of the squared error (default 1: Eq. 10 as printed).
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] != t.size:
        raise ValueError(f"q must be (len(t), J), got {q.shape} for {t.size} times")
    if n_harmonics < 1:
        raise ValueError(f"n_harmonics must be ≥ 1, got {n_harmonics}")
    with threadpool_limits(limits=1, user_api="blas"):  # small least squares: threads only cost (15× here)
        return _fit(t, q, n_harmonics, frequency_range_hz, weights)


def _fit(t, q, n_harmonics, frequency_range_hz, weights) -> FourierFit:
    w = np.ones(q.shape[1]) if weights is None else np.asarray(weights, dtype=float)
    tau = t - t[0]
    qw = q * w
    lo, hi = (2 * np.pi * f for f in frequency_range_hz)
    span = max(tau[-1], 1e-9)
    # Grid fine enough that neighbouring ω differ by < 1/10 of a cycle over the trial.
    n_grid = int(np.clip((hi - lo) * span / (2 * np.pi) * 10, 50, 5000))
    grid = np.linspace(lo, hi, n_grid)
    costs = [_residual(tau, qw, om, n_harmonics) for om in grid]
    k = int(np.argmin(costs))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(
        lambda om: _residual(tau, qw, om, n_harmonics), bounds=(a, b), method="bounded", options={"xatol": 1e-10}
    )
    omega = float(res.x) if res.fun <= costs[k] else float(grid[k])
    A = design_matrix(tau, omega, n_harmonics)
    coef, *_ = np.linalg.lstsq(A, q, rcond=None)
    return FourierFit(n_harmonics=n_harmonics, omega=omega, coefficients=coef, t0=float(t[0]))


def harmonic_selection(
    t: np.ndarray,
    q: np.ndarray,
    v: np.ndarray | None = None,
    a: np.ndarray | None = None,
    *,
    harmonics: range = range(1, 11),
) -> list[dict]:
    """RMSD of the fitted angles, velocities and accelerations per N_H (paper Fig. 5).

    ``v`` and ``a`` default to numerical derivatives of ``q`` (``np.gradient``).
    Angles are reported in deg (deg/s, deg/s²), the pelvis translations in cm (cm/s, cm/s²);
    each "mean" averages the 15 angles or the 3 translations, as Table I does.
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.shape != (t.size, N_DOF):
        raise ValueError(f"q must be (len(t), 18) in gaitsam order, got {q.shape}")
    v = np.gradient(q, t, axis=0) if v is None else np.asarray(v, dtype=float)
    a = np.gradient(v, t, axis=0) if a is None else np.asarray(a, dtype=float)
    rows = []
    for n_h in harmonics:
        fit = fit_fourier_series(t, q, n_h)
        qf, vf, af = fit.evaluate(t)
        row: dict = {"n_harmonics": n_h, "omega": fit.omega, "stride_frequency_hz": fit.omega / (2 * np.pi)}
        for name, est, ref in (("angle", qf, q), ("velocity", vf, v), ("acceleration", af, a)):
            rmsd = np.sqrt(np.mean((est - ref) ** 2, axis=0))
            row[f"{name}_rmsd_deg"] = float(np.rad2deg(rmsd[ROTATION_INDICES]).mean())
            row[f"{name}_rmsd_cm"] = float(100.0 * rmsd[TRANSLATION_INDICES].mean())
            row[f"{name}_rmsd_per_dof"] = {
                COORDINATE_NAMES[j]: float(np.rad2deg(rmsd[j]) if j in ROTATION_INDICES else 100.0 * rmsd[j])
                for j in range(N_DOF)
            }
        rows.append(row)
    return rows


def plot_harmonic_selection(tables: list[list[dict]], path: str | Path, *, chosen: int | None = 4) -> Path:
    """Fig. 5-style figure: mean ± SD over trials of the angle, velocity and acceleration
    RMSD against N_H; written atomically as PNG."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gaitsam.io.atomic import atomic_write_bytes

    n = [r["n_harmonics"] for r in tables[0]]
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4), constrained_layout=True)
    for ax, (key, unit) in zip(axes, (("angle", "deg"), ("velocity", "deg/s"), ("acceleration", "deg/s²"))):
        vals = np.array([[r[f"{key}_rmsd_deg"] for r in tab] for tab in tables])
        ax.errorbar(n, vals.mean(axis=0), yerr=vals.std(axis=0), marker="o", capsize=3)
        if chosen is not None:
            ax.axvline(chosen, color="grey", ls="--", lw=1)
        ax.set_xlabel("number of harmonics $N_H$")
        ax.set_ylabel(f"mean {key} RMSD ({unit})")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("Fourier-series fit of the reference joint angles (Eq. 10; cf. paper Fig. 5)")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return atomic_write_bytes(Path(path), buf.getvalue())
