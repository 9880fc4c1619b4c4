"""IMU-to-central-marker rotation and IMU–camera time offset (paper Sec. II.B.1).

The paper aligned the IMU with its central marker from centripetal accelerations;
aligning angular velocities is the equivalent, simpler route (PAPER.md).  A unit is
waved in view of a camera:

1. the marker-derived body angular velocity is ``ω_v(t) = Log(R_kᵀ R_k+1) / Δt``;
2. the clocks are aligned first by cross-correlating ``|ω|`` (rotation-invariant),
   with a parabola through the correlation peak for sub-sample precision;
3. the rotation follows from Wahba's problem on the paired vectors
   (``ω_imu = imu_R_v ω_v``), then rotation and offset are refined jointly by least
   squares on the angular-velocity residual.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError


def marker_angular_velocity(t: np.ndarray, w_R_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame angular velocity between consecutive marker orientations, at mid-times."""
    R = Rotation.from_matrix(np.asarray(w_R_v))
    rel = (R[:-1].inv() * R[1:]).as_rotvec()
    dt = np.diff(t)
    return 0.5 * (t[1:] + t[:-1]), rel / dt[:, None]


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
        RMS angular-velocity residual after alignment (rad/s).
    report_ : dict
    """

    max_offset_s: float = 0.5
    grid_hz: float = 200.0
    min_rotation_rad_s: float = 0.5

    def estimate(
        self, t_imu: np.ndarray, gyro: np.ndarray, t_camera: np.ndarray, w_R_v: np.ndarray
    ) -> ImuMarkerAlignment:
        t_imu = np.asarray(t_imu, dtype=float)
        gyro = np.asarray(gyro, dtype=float)
        t_mid, omega_v = marker_angular_velocity(np.asarray(t_camera, dtype=float), np.asarray(w_R_v))
        if t_mid.size < 30:
            raise CalibrationError(f"only {t_mid.size + 1} marker frames: record at least 5 s of motion in view")
        rms = float(np.sqrt(np.mean(np.sum(omega_v**2, axis=1))))
        spread = np.linalg.svd(omega_v - omega_v.mean(0), compute_uv=False)
        if rms < self.min_rotation_rad_s or spread[1] < 0.2 * spread[0]:
            raise CalibrationError(
                f"the unit barely turned (RMS {rms:.2f} rad/s) or turned about one axis only: "
                "wave it about all three axes for 10–20 s in view of the camera"
            )
        offset = self._coarse_offset(t_imu, gyro, t_mid, omega_v)
        imu_R_v = self._wahba(t_imu + offset, gyro, t_mid, omega_v)
        x0 = np.concatenate([Rotation.from_matrix(imu_R_v).as_rotvec(), [offset]])

        def residual(x: np.ndarray) -> np.ndarray:
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            pred = omega_v @ R.T
            meas = self._interp(t_imu + x[3], gyro, t_mid)
            ok = np.isfinite(meas[:, 0])
            return (meas[ok] - pred[ok]).ravel()

        sol = least_squares(residual, x0, x_scale=np.array([0.01, 0.01, 0.01, 0.001]))
        self.v_R_imu_ = Rotation.from_rotvec(sol.x[:3]).as_matrix().T
        self.time_offset_ = float(sol.x[3])
        res = residual(sol.x).reshape(-1, 3)
        self.residual_rms_ = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
        self.report_ = {
            "time_offset_s": self.time_offset_,
            "coarse_time_offset_s": float(offset),
            "angular_velocity_residual_rms_rad_s": self.residual_rms_,
            "angular_velocity_rms_rad_s": rms,
            "pairs": int(res.shape[0]),
        }
        return self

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
