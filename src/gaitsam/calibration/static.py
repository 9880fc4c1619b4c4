"""Static-interval detection for IMU calibration (Tedaldi et al. 2014, Sec. IV).

A sample is static when the variance of the accelerometer over a short window
stays below a threshold.  As in Tedaldi et al., the threshold is a multiple of the
variance measured during the initial static period (the sensor left still before
it is moved), so that it adapts to each sensor's noise; an absolute floor keeps it
meaningful when the initial period is missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.calibration import CalibrationError


@dataclass(frozen=True)
class StaticInterval:
    """One static interval: sample range [start, stop) and its mean readings."""

    start: int
    stop: int
    t_start: float
    t_stop: float
    acc_mean: np.ndarray
    gyro_mean: np.ndarray | None

    @property
    def duration(self) -> float:
        return self.t_stop - self.t_start


def _moving_variance(x: np.ndarray, half_window: int) -> np.ndarray:
    """Sum over axes of the centred moving variance of x (N, 3)."""
    n = x.shape[0]
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    c2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    lo = np.clip(np.arange(n) - half_window, 0, n)
    hi = np.clip(np.arange(n) + half_window + 1, 0, n)
    count = (hi - lo)[:, None]
    mean = (c1[hi] - c1[lo]) / count
    var = (c2[hi] - c2[lo]) / count - mean**2
    return np.clip(var, 0.0, None).sum(axis=1)


def detect_static_intervals(
    t: np.ndarray,
    acc: np.ndarray,
    gyro: np.ndarray | None = None,
    *,
    window_s: float = 0.5,
    initial_static_s: float | None = None,
    threshold_factor: float = 6.0,
    min_variance: float = 2e-3,
    min_duration_s: float = 1.0,
    trim_s: float = 0.1,
) -> list[StaticInterval]:
    """Find the intervals in which the sensor is still.

    Parameters
    ----------
    t : (N,) array
        Sample times (s), increasing.
    acc : (N, 3) array
        Accelerometer samples (any consistent unit, usually m/s²).
    gyro : (N, 3) array, optional
        Gyroscope samples; their interval means are reported when given.
    window_s : float
        Length of the moving-variance window.
    initial_static_s : float, optional
        Length of the initial static period used to set the threshold
        (``threshold_factor`` × its variance, Tedaldi's rule).  When None the
        absolute ``min_variance`` is the threshold.
    min_variance : float
        Floor of the threshold, (m/s²)² summed over axes.
    min_duration_s : float
        Shorter still periods are ignored (a pause in a motion is not a pose).
    trim_s : float
        Removed at each end of an interval, where the variance window straddles motion.

    Returns
    -------
    list of StaticInterval, in time order.
    """
    t = np.asarray(t, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3 or acc.shape[0] != t.size:
        raise CalibrationError(f"acc must be (N, 3) with N = len(t) = {t.size}, got {acc.shape}")
    if t.size < 10:
        raise CalibrationError(f"only {t.size} samples: record at least a few seconds")
    dt = float(np.median(np.diff(t)))
    half = max(1, round(window_s / dt / 2))
    variance = _moving_variance(acc, half)
    threshold = min_variance
    if initial_static_s is not None:
        n0 = round(initial_static_s / dt)
        if n0 < 2 * half + 1:
            raise CalibrationError(f"initial_static_s = {initial_static_s} s is shorter than the {window_s} s window")
        threshold = max(threshold, threshold_factor * float(np.median(variance[half : n0 - half])))
    still = variance < threshold
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    trim = round(trim_s / dt)
    intervals = []
    for start, stop in zip(edges[::2], edges[1::2]):
        start, stop = start + trim, stop - trim
        if stop - start < 2 or t[stop - 1] - t[start] < min_duration_s:
            continue
        intervals.append(
            StaticInterval(
                start=int(start),
                stop=int(stop),
                t_start=float(t[start]),
                t_stop=float(t[stop - 1]),
                acc_mean=acc[start:stop].mean(axis=0),
                gyro_mean=None if gyro is None else np.asarray(gyro, dtype=float)[start:stop].mean(axis=0),
            )
        )
    return intervals


def count_distinct_orientations(directions: np.ndarray, min_angle_deg: float = 10.0) -> int:
    """Number of gravity directions (rows, any norm) that differ by more than ``min_angle_deg``."""
    units = np.asarray(directions, dtype=float)
    units = units / np.linalg.norm(units, axis=1, keepdims=True)
    kept: list[np.ndarray] = []
    cos_limit = np.cos(np.deg2rad(min_angle_deg))
    for u in units:
        if all(float(u @ k) < cos_limit for k in kept):
            kept.append(u)
    return len(kept)
