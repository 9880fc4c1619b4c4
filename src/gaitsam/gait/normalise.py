"""Cycle normalisation: any signal resampled to 0–100 % of each stride.

A stride runs from one heel strike to the next heel strike of the same foot.
Clinical curves use 101 points (every 1 %); the Gait Deviation Index and the
Schwartz 2008 normative data use 51 points (every 2 %).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np

CLINICAL_POINTS: Final = 101
GDI_POINTS: Final = 51


class NormalisationError(ValueError):
    """A stride that cannot be normalised; the message names it."""


def cycle_percent(n_points: int = CLINICAL_POINTS) -> np.ndarray:
    """The gait-cycle percentages of ``n_points`` equally spaced samples (0 … 100)."""
    return np.linspace(0.0, 100.0, n_points)


def normalise_cycle(
    t: np.ndarray,
    signal: np.ndarray,
    t_start: float,
    t_end: float,
    n_points: int = CLINICAL_POINTS,
) -> np.ndarray:
    """Resample ``signal`` (N,) or (N, ...) over one stride ``[t_start, t_end]``.

    Linear interpolation at ``n_points`` equally spaced times; the stride must lie
    inside ``t`` (no extrapolation).  Returns ``(n_points, ...)``.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    x = np.asarray(signal, dtype=float)
    if x.shape[0] != t.size:
        raise NormalisationError(f"signal has {x.shape[0]} samples but t has {t.size}")
    if not t_end > t_start:
        raise NormalisationError(f"stride end {t_end} must be after its start {t_start}")
    if t_start < t[0] - 1e-9 or t_end > t[-1] + 1e-9:
        raise NormalisationError(
            f"stride [{t_start:.3f}, {t_end:.3f}] s is outside the signal's span [{t[0]:.3f}, {t[-1]:.3f}] s"
        )
    tq = np.linspace(t_start, t_end, n_points)
    flat = x.reshape(t.size, -1)
    if not np.all(np.isfinite(flat[(t >= t_start - 1e-9) & (t <= t_end + 1e-9)])):
        raise NormalisationError(f"signal has NaN/inf inside the stride [{t_start:.3f}, {t_end:.3f}] s")
    out = np.column_stack([np.interp(tq, t, flat[:, j]) for j in range(flat.shape[1])])
    return out.reshape((n_points, *x.shape[1:]))


def normalise_strides(
    t: np.ndarray,
    signal: np.ndarray,
    strides: Sequence[tuple[float, float]],
    n_points: int = CLINICAL_POINTS,
) -> np.ndarray:
    """Resample ``signal`` over each ``(t_start, t_end)`` stride: ``(K, n_points, ...)``."""
    if len(strides) == 0:
        raise NormalisationError("no strides to normalise")
    return np.stack([normalise_cycle(t, signal, a, b, n_points) for a, b in strides])


def resample_cycle(curves: np.ndarray, n_points: int, axis: int = -1) -> np.ndarray:
    """Resample cycle-normalised curves (e.g. 101 → 51 points) along ``axis``."""
    curves = np.asarray(curves, dtype=float)
    n_in = curves.shape[axis]
    if n_in == n_points:
        return curves
    src = np.linspace(0.0, 100.0, n_in)
    dst = np.linspace(0.0, 100.0, n_points)
    return np.apply_along_axis(lambda c: np.interp(dst, src, c), axis, curves)
