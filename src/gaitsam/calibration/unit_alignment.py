"""IMU-to-central-marker rotation and IMU–camera time offset (paper Sec. II.B.1).

The paper aligned the IMU with its central marker from centripetal accelerations;
aligning angular velocities is the equivalent, simpler route (the paper aligns them).  A unit is
waved in view of a camera:

1. the marker-derived body angular velocity is ``ω_v(t) = Log(R_kᵀ R_k+1) / Δt``;
2. the clocks are aligned first by cross-correlating ``|ω|`` (rotation-invariant),
   with a parabola through the correlation peak for sub-sample precision;
3. the rotation follows from Wahba's problem on the paired vectors
   (``ω_imu = imu_R_v ω_v + b``), then rotation, offset and the gyroscope bias ``b`` are
   refined jointly by robust least squares (soft-L1) on the mean-rate residual.

A marker's orientation is noisy (about a degree for a 3.6 cm ArUco at 1.5 m), and the rate
between consecutive 60 Hz frames would carry that noise times 60: the rates compared are
therefore mean rates over ``interval_s`` (0.25 s): ``Log(R_kᵀ R_j) / Δt`` for marker frames
that many captures apart, against the gyroscope integrated over the same interval.  A
recording whose residual stays large against its motion (a walking trial, another unit's
IMU) or whose offset sits at the edge of the search range is refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError

MAX_RELATIVE_RESIDUAL = 0.25
"""Refuse when the RMS angular-velocity residual exceeds this fraction of the RMS motion."""
MAX_OUTLIER_FRACTION = 0.2
"""Refuse when more than this share of the rate pairs are outliers.  A marker pose left flipped
spoils both pairs it ends (as their first and as their last frame): 10 % of flipped frames make
20 % of outlier pairs.  At 10 % the simulated waves of half the seeds of ``paper2021`` were refused
(10-11 % of outlier pairs, residual 11-14 % of the motion, well inside MAX_RELATIVE_RESIDUAL)."""


@dataclass
class ImuMarkerAlignment:
    """Estimate ``v_R_imu`` and the clock offset from a dynamic recording.

    Parameters
    ----------
    max_offset_s : float
        The search range of the clock offset, ±.
    grid_hz : float
        Common grid on which |ω| is cross-correlated.
    min_rotation_rad_s : float
        The recording must turn faster than this (RMS), about at least two axes.

    Attributes
    ----------
    v_R_imu_ : (3, 3) array
        IMU orientation in the central marker frame.
    time_offset_ : float
        Add it to IMU timestamps to get camera time (s).
    residual_rms_ : float
        RMS angular-velocity residual after alignment, outlier pairs left out (rad/s).
    gyro_bias_ : (3,) array
        Gyroscope bias seen during the recording (rad/s).
    report_ : dict
    """

    max_offset_s: float = 0.5
    grid_hz: float = 200.0
    min_rotation_rad_s: float = 0.5
    interval_s: float = 0.25

    def estimate(
        self,
        t_imu: np.ndarray,
        gyro: np.ndarray,
        t_camera: np.ndarray,
        w_R_v: np.ndarray,
        frame: np.ndarray | None = None,
    ) -> ImuMarkerAlignment:
        """From the gyroscope (IMU clock) and the unit's orientations (camera clock, one
        camera, time order; ``frame`` its capture indices)."""
        t_imu = np.asarray(t_imu, dtype=float)
        gyro = np.asarray(gyro, dtype=float)
        t_camera = np.asarray(t_camera, dtype=float)
        k, j = self._pairs(t_camera, frame)
        if k.size < 30:
            raise CalibrationError(
                f"only {k.size} pairs of marker frames {self.interval_s} s apart: record at least 5 s of motion in view"
            )
        R = Rotation.from_matrix(np.asarray(w_R_v))
        dt = t_camera[j] - t_camera[k]
        rate_v = (R[k].inv() * R[j]).as_rotvec() / dt[:, None]
        t_mid = 0.5 * (t_camera[k] + t_camera[j])
        rms = float(np.sqrt(np.mean(np.sum(rate_v**2, axis=1))))
        spread = np.linalg.svd(rate_v - rate_v.mean(0), compute_uv=False)
        if rms < self.min_rotation_rad_s or spread[1] < 0.2 * spread[0]:
            raise CalibrationError(
                f"the unit barely turned (RMS {rms:.2f} rad/s) or turned about one axis only: "
                "wave it about all three axes for 10–20 s in view of the camera"
            )
        smooth = self._boxcar(t_imu, gyro)
        offset = self._coarse_offset(t_imu, smooth, t_mid, rate_v)
        imu_R_v = self._wahba(t_imu + offset, smooth, t_mid, rate_v)
        x0 = np.concatenate([Rotation.from_matrix(imu_R_v).as_rotvec(), [offset], np.zeros(3)])
        # Pairs the IMU covers even if the offset moves by 0.1 s from the coarse one, so that
        # the residual keeps its length.
        inside = (t_camera[k] - offset - 0.1 >= t_imu[0]) & (t_camera[j] - offset + 0.1 <= t_imu[-1])
        t_a, t_b, rate_v = t_camera[k][inside], t_camera[j][inside], rate_v[inside]

        def residual(x: np.ndarray) -> np.ndarray:
            Rx = Rotation.from_rotvec(x[:3]).as_matrix()
            rate_imu, ok = self._imu_increments(t_imu + x[3], gyro - x[4:7], t_a, t_b)
            return np.where(ok[:, None], rate_imu - rate_v @ Rx.T, 0.0).ravel()

        # Soft-L1 at 0.3 rad/s: a marker pose left flipped makes one outlier rate.
        # A few dozen evaluations converge on a good recording; a wrong one need not converge
        # to be refused.
        def fit(fun, x):
            return least_squares(
                fun,
                x,
                x_scale=np.array([0.01, 0.01, 0.01, 0.001, 0.01, 0.01, 0.01]),
                loss="soft_l1",
                f_scale=0.3,
                max_nfev=60,
            )

        def outliers(x):
            norms = np.linalg.norm(residual(x).reshape(-1, 3), axis=1)
            return norms, norms < max(5.0 * np.median(norms), 0.05)

        sol = fit(residual, x0)
        norms, inliers = outliers(sol.x)
        if not inliers.all():
            # Soft-L1 still lets a flipped pose (a 40° jump) pull: 7 % of flipped frames moved the
            # rotation by 1°.  Fit again on the inlier pairs alone.
            keep = inliers[:, None]
            sol = fit(lambda x: (residual(x).reshape(-1, 3) * keep).ravel(), sol.x)
            norms, inliers = outliers(sol.x)
        self.v_R_imu_ = Rotation.from_rotvec(sol.x[:3]).as_matrix().T
        self.time_offset_ = float(sol.x[3])
        self.gyro_bias_ = sol.x[4:7].copy()
        self.residual_rms_ = float(np.sqrt(np.mean(norms[inliers] ** 2)))
        self.report_ = {
            "time_offset_s": self.time_offset_,
            "coarse_time_offset_s": float(offset),
            "angular_velocity_residual_rms_rad_s": self.residual_rms_,
            "angular_velocity_rms_rad_s": rms,
            "gyro_bias_rad_s": self.gyro_bias_.tolist(),
            "interval_s": self.interval_s,
            "pairs": int(norms.size),
            "outlier_pairs": int((~inliers).sum()),
        }
        if self.residual_rms_ > MAX_RELATIVE_RESIDUAL * rms or (~inliers).mean() > MAX_OUTLIER_FRACTION:
            raise CalibrationError(
                f"the IMU's and the marker's angular velocities disagree (residual {self.residual_rms_:.2f} rad/s "
                f"for {rms:.2f} rad/s of motion, {100 * (~inliers).mean():.0f} % outliers): the IMU is not the one "
                "on this unit, or the recording is not the unit waved rigidly in view (a walking trial?); wave the "
                "unit alone about all three axes for 10–20 s"
            )
        if abs(self.time_offset_) > 0.9 * self.max_offset_s:
            raise CalibrationError(
                f"the clock offset came out at {1000 * self.time_offset_:.0f} ms, at the edge of the ±"
                f"{1000 * self.max_offset_s:.0f} ms search: the IMU and camera recordings do not overlap in time, "
                "or the offset is larger; check the timestamps (or raise max_offset_s)"
            )
        return self

    def _pairs(self, t: np.ndarray, frame: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (k, j) of frames ``interval_s`` apart (the same number of captures apart
        when ``frame`` is given, within 25 % of the interval otherwise)."""
        if frame is not None:
            frame = np.asarray(frame)
            period = float(np.median(np.diff(t) / np.maximum(np.diff(frame), 1)))
            m = max(1, round(self.interval_s / period))
            j = np.searchsorted(frame, frame + m)
            ok = (j < frame.size) & (frame[np.minimum(j, frame.size - 1)] == frame + m)
            return np.flatnonzero(ok), j[ok]
        j = np.searchsorted(t, t + self.interval_s)
        j = np.minimum(j, t.size - 1)
        ok = np.abs((t[j] - t) - self.interval_s) < 0.25 * self.interval_s
        return np.flatnonzero(ok), j[ok]

    def _boxcar(self, t: np.ndarray, gyro: np.ndarray) -> np.ndarray:
        """The gyroscope averaged over ``interval_s`` (centred), like the marker increments."""
        dt = float(np.median(np.diff(t)))
        n = max(1, round(self.interval_s / dt))
        kernel = np.ones(n) / n
        return np.column_stack([np.convolve(gyro[:, i], kernel, mode="same") for i in range(3)])

    @staticmethod
    def _imu_increments(
        t: np.ndarray, omega: np.ndarray, t_a: np.ndarray, t_b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean rate ``Log(R(t_a)ᵀ R(t_b)) / (t_b − t_a)`` of the integrated gyroscope between
        camera-clock times; ``ok`` is False where the IMU does not cover the interval."""
        step = 0.5 * (omega[1:] + omega[:-1])
        dt = np.diff(t)
        increments = Rotation.from_rotvec(step * dt[:, None]).as_quat().tolist()
        # The running product q_{i+1} = q_i ⊗ Δq_i (scalar last), on Python floats: a loop of
        # a few thousand steps is faster so than through numpy scalars.
        a, b, c, d = 0.0, 0.0, 0.0, 1.0
        out = [(a, b, c, d)]
        for x, y, z, w in increments:
            a, b, c, d = (
                d * x + a * w + b * z - c * y,
                d * y - a * z + b * w + c * x,
                d * z + a * y - b * x + c * w,
                d * w - a * x - b * y - c * z,
            )
            out.append((a, b, c, d))
        q = np.asarray(out)
        R = Rotation.from_quat(q)
        ok = (t_a >= t[0]) & (t_b <= t[-1])

        def at(times):
            i = np.clip(np.searchsorted(t, times) - 1, 0, t.size - 2)
            s = np.clip((times - t[i]) / dt[i], 0.0, 1.0)
            return R[i] * Rotation.from_rotvec(step[i] * (s * dt[i])[:, None])

        rate = (at(t_a).inv() * at(t_b)).as_rotvec() / (t_b - t_a)[:, None]
        return rate, ok

    @staticmethod
    def _interp(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
        out = np.stack([np.interp(t, t_src, values[:, i], left=np.nan, right=np.nan) for i in range(3)], axis=1)
        return out

    def _coarse_offset(self, t_imu, gyro, t_mid, omega_v) -> float:
        lo = max(t_imu[0], t_mid[0]) - self.max_offset_s
        hi = min(t_imu[-1], t_mid[-1]) + self.max_offset_s
        grid = np.arange(lo, hi, 1.0 / self.grid_hz)
        a = np.interp(grid, t_imu, np.linalg.norm(gyro, axis=1), left=0.0, right=0.0)
        b = np.interp(grid, t_mid, np.linalg.norm(omega_v, axis=1), left=0.0, right=0.0)
        a -= a[a != 0].mean()
        b -= b[b != 0].mean()
        max_lag = round(self.max_offset_s * self.grid_hz)
        lags = np.arange(-max_lag, max_lag + 1)
        corr = np.array([np.dot(a[max(0, -k) : a.size - max(0, k)], b[max(0, k) : b.size - max(0, -k)]) for k in lags])
        i = int(np.argmax(corr))
        frac = 0.0
        if 0 < i < corr.size - 1:
            c0, c1, c2 = corr[i - 1], corr[i], corr[i + 1]
            denom = c0 - 2 * c1 + c2
            frac = 0.5 * (c0 - c2) / denom if denom != 0 else 0.0
        # a(grid + lag) matches b(grid): IMU time + lag/grid_hz = camera time.
        return float((lags[i] + frac) / self.grid_hz)

    def _wahba(self, t_imu_aligned, gyro, t_mid, omega_v) -> np.ndarray:
        meas = self._interp(t_imu_aligned, gyro, t_mid)
        ok = np.isfinite(meas[:, 0])
        rot, _ = Rotation.align_vectors(meas[ok], omega_v[ok])
        return rot.as_matrix()  # imu_R_v
