"""IMU intrinsic calibration without external equipment (Tedaldi, Pretto & Menegatti 2014).

The sensor is left still, then placed in a series of static orientations with short
rotations between them.  The paper's ref. [27]:

    D. Tedaldi, A. Pretto, E. Menegatti, "A robust and easy to implement method for
    IMU calibration without external equipments", ICRA 2014, pp. 3042–3049.

Error models (Tedaldi Eq. 1–9), with ``S`` the sensor's raw reading and ``O`` the
orthogonal body frame (its x axis along the accelerometer's x, its y in the
accelerometer's x–y plane):

- accelerometer ``a_O = T_a K_a (a_S + b_a)``, ``T_a = [[1, −α_yz, α_zy], [0, 1, −α_zx],
  [0, 0, 1]]``, ``K_a = diag(s_x, s_y, s_z)``: 9 parameters, fitted so that every
  static mean has the norm of g (Eq. 10);
- gyroscope ``ω_O = T_g K_g (ω_S + b_g)``, ``T_g = [[1, −γ_yz, γ_zy], [γ_xz, 1, −γ_zx],
  [−γ_xy, γ_yx, 1]]``: the bias from the initial static interval, then 9 parameters
  fitted by integrating between consecutive static poses and matching the gravity
  direction that the calibrated accelerometer sees at the next pose (Eq. 13–16).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import tomli_w
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.static import StaticInterval, count_distinct_orientations, detect_static_intervals
from gaitsam.conventions import GRAVITY_MAGNITUDE
from gaitsam.io.atomic import atomic_write_text

MIN_DISTINCT_ORIENTATIONS = 9
"""Tedaldi et al. advise at least 9 distinct static orientations for the 9 parameters."""


@dataclass
class AccelerometerModel:
    """``a_O = T_a K_a (a_S + b_a)`` (Tedaldi Eq. 9)."""

    misalignment: np.ndarray = field(default_factory=lambda: np.zeros(3))  # α_yz, α_zy, α_zx (rad)
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def T(self) -> np.ndarray:
        a_yz, a_zy, a_zx = self.misalignment
        return np.array([[1.0, -a_yz, a_zy], [0.0, 1.0, -a_zx], [0.0, 0.0, 1.0]])

    @property
    def matrix(self) -> np.ndarray:
        return self.T @ np.diag(self.scale)

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """Calibrated readings from raw ones, rows of 3."""
        return (np.asarray(raw, dtype=float) + self.bias) @ self.matrix.T

    def invert(self, calibrated: np.ndarray) -> np.ndarray:
        """Raw readings that this model maps to ``calibrated`` (used by simulators)."""
        return np.asarray(calibrated, dtype=float) @ np.linalg.inv(self.matrix).T - self.bias

    @staticmethod
    def from_vector(x: np.ndarray) -> AccelerometerModel:
        return AccelerometerModel(misalignment=x[0:3].copy(), scale=x[3:6].copy(), bias=x[6:9].copy())

    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.misalignment, self.scale, self.bias])


@dataclass
class GyroscopeModel:
    """``ω_O = T_g K_g (ω_S + b_g)`` (Tedaldi Eq. 8)."""

    misalignment: np.ndarray = field(default_factory=lambda: np.zeros(6))  # γ_yz, γ_zy, γ_xz, γ_zx, γ_xy, γ_yx
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def T(self) -> np.ndarray:
        g_yz, g_zy, g_xz, g_zx, g_xy, g_yx = self.misalignment
        return np.array([[1.0, -g_yz, g_zy], [g_xz, 1.0, -g_zx], [-g_xy, g_yx, 1.0]])

    @property
    def matrix(self) -> np.ndarray:
        return self.T @ np.diag(self.scale)

    def apply(self, raw: np.ndarray) -> np.ndarray:
        return (np.asarray(raw, dtype=float) + self.bias) @ self.matrix.T

    def invert(self, calibrated: np.ndarray) -> np.ndarray:
        return np.asarray(calibrated, dtype=float) @ np.linalg.inv(self.matrix).T - self.bias


def integrate_gyro(t: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Body-frame rotation ``R(t_end)ᵀ-style`` increment Π Exp(ω̄ dt) over the samples (midpoint rule)."""
    R = np.eye(3)
    if t.size < 2:
        return R
    mid = 0.5 * (omega[1:] + omega[:-1]) * np.diff(t)[:, None]
    for step in Rotation.from_rotvec(mid).as_matrix():
        R = R @ step
    return R


@dataclass
class ImuIntrinsicCalibration:
    """Estimate accelerometer and gyroscope intrinsics from a multi-pose recording.

    Parameters
    ----------
    initial_static_s : float
        Length of the still period at the start (sets the static threshold and the
        gyroscope bias).
    min_static_s : float
        Minimum duration of a static pose.
    min_orientations : int
        Refuse recordings with fewer distinct static orientations.
    gravity : float
        Local gravity magnitude (m/s²).

    Attributes
    ----------
    accelerometer_ : AccelerometerModel
    gyroscope_ : GyroscopeModel
    static_intervals_ : list of StaticInterval
    report_ : dict
        Residuals (|g| error of every static pose in m/s² and mg, gravity-direction
        error after integration in degrees) and the number of usable poses.

    Notes
    -----
    Tedaldi, Pretto & Menegatti, ICRA 2014 (the paper's ref. [27]).
    """

    initial_static_s: float = 2.0
    min_static_s: float = 1.0
    min_orientations: int = MIN_DISTINCT_ORIENTATIONS
    gravity: float = GRAVITY_MAGNITUDE

    def calibrate(self, t: np.ndarray, acc: np.ndarray, gyro: np.ndarray) -> ImuIntrinsicCalibration:
        t = np.asarray(t, dtype=float)
        acc = np.asarray(acc, dtype=float)
        gyro = np.asarray(gyro, dtype=float)
        intervals = detect_static_intervals(
            t, acc, gyro, initial_static_s=self.initial_static_s, min_duration_s=self.min_static_s
        )
        if not intervals or intervals[0].t_start > t[0] + 0.5:
            raise CalibrationError(
                f"the recording must start with at least {self.initial_static_s} s of the sensor lying still "
                "(it sets the static threshold and the gyroscope bias)"
            )
        self.static_intervals_ = intervals
        means = np.array([iv.acc_mean for iv in intervals])
        n_distinct = count_distinct_orientations(means)
        if n_distinct < self.min_orientations:
            raise CalibrationError(
                f"only {n_distinct} distinct static orientation(s) found in {len(intervals)} static interval(s); "
                f"the 9-parameter model needs at least {self.min_orientations}: hold the sensor still for "
                f"≥ {self.min_static_s} s in each of {self.min_orientations}+ orientations that differ by > 10°"
            )
        self.accelerometer_ = self._fit_accelerometer(means)
        self.gyroscope_ = self._fit_gyroscope(t, acc, gyro, intervals)
        self.report_ = self._report(t, acc, gyro, intervals, n_distinct)
        return self

    # ------------------------------------------------------------------ accelerometer (Eq. 10)
    def _fit_accelerometer(self, means: np.ndarray) -> AccelerometerModel:
        def residual(x: np.ndarray) -> np.ndarray:
            calibrated = AccelerometerModel.from_vector(x).apply(means)
            return self.gravity**2 - np.sum(calibrated**2, axis=1)

        x0 = np.concatenate([np.zeros(3), np.ones(3), np.zeros(3)])
        sol = least_squares(residual, x0, method="lm", xtol=1e-14, ftol=1e-14)
        return AccelerometerModel.from_vector(sol.x)

    # ------------------------------------------------------------------ gyroscope (Eq. 13–16)
    def _fit_gyroscope(
        self, t: np.ndarray, acc: np.ndarray, gyro: np.ndarray, intervals: list[StaticInterval]
    ) -> GyroscopeModel:
        bias = -intervals[0].gyro_mean  # ω_S + b_g = 0 when still
        gravity_dirs = self.accelerometer_.apply(np.array([iv.acc_mean for iv in intervals]))
        gravity_dirs /= np.linalg.norm(gravity_dirs, axis=1, keepdims=True)
        segments = [(a.stop - 1, b.start + 1) for a, b in itertools.pairwise(intervals)]

        def residual(x: np.ndarray) -> np.ndarray:
            model = GyroscopeModel(misalignment=x[:6], scale=x[6:9], bias=bias)
            res = []
            for k, (i0, i1) in enumerate(segments):
                omega = model.apply(gyro[i0:i1])
                dR = integrate_gyro(t[i0:i1], omega)
                # g_body(k+1) = ΔRᵀ g_body(k): the world-fixed gravity seen after the rotation.
                res.append(dR.T @ gravity_dirs[k] - gravity_dirs[k + 1])
            return np.concatenate(res)

        x0 = np.concatenate([np.zeros(6), np.ones(3)])
        sol = least_squares(residual, x0, method="lm", xtol=1e-12, ftol=1e-12)
        return GyroscopeModel(misalignment=sol.x[:6], scale=sol.x[6:9], bias=bias)

    def _report(self, t, acc, gyro, intervals, n_distinct) -> dict:
        calibrated = self.accelerometer_.apply(np.array([iv.acc_mean for iv in intervals]))
        g_err = np.linalg.norm(calibrated, axis=1) - self.gravity
        raw_err = np.linalg.norm([iv.acc_mean for iv in intervals], axis=1) - self.gravity
        gravity_dirs = calibrated / np.linalg.norm(calibrated, axis=1, keepdims=True)
        angles = []
        for k, (a, b) in enumerate(itertools.pairwise(intervals)):
            i0, i1 = a.stop - 1, b.start + 1
            dR = integrate_gyro(t[i0:i1], self.gyroscope_.apply(gyro[i0:i1]))
            c = np.clip((dR.T @ gravity_dirs[k]) @ gravity_dirs[k + 1], -1.0, 1.0)
            angles.append(np.degrees(np.arccos(c)))
        to_mg = 1000.0 / self.gravity
        return {
            "static_intervals": len(intervals),
            "distinct_orientations": n_distinct,
            "gravity_norm_rms_before_mg": float(np.sqrt(np.mean(raw_err**2)) * to_mg),
            "gravity_norm_rms_after_mg": float(np.sqrt(np.mean(g_err**2)) * to_mg),
            "gravity_norm_max_after_mg": float(np.max(np.abs(g_err)) * to_mg),
            "gyro_gravity_direction_rms_deg": float(np.sqrt(np.mean(np.square(angles)))) if angles else 0.0,
        }

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        a, g = self.accelerometer_, self.gyroscope_
        return {
            "method": "Tedaldi, Pretto & Menegatti, ICRA 2014",
            "model": "calibrated = T K (raw + b)",
            "accelerometer": {
                "misalignment_rad": {"yz": a.misalignment[0], "zy": a.misalignment[1], "zx": a.misalignment[2]},
                "scale": a.scale.tolist(),
                "bias": a.bias.tolist(),
            },
            "gyroscope": {
                "misalignment_rad": dict(zip(_GYRO_MISALIGNMENT, map(float, g.misalignment))),
                "scale": g.scale.tolist(),
                "bias": g.bias.tolist(),
            },
            "quality": self.report_,
        }

    def save(self, path, *, unit: str | None = None) -> None:
        """Write the intrinsics as TOML (with the unit's name when given, for ``calibrate apply``)."""
        d = self.to_dict()
        if unit is not None:
            d = {"unit": unit, **d}
        d["accelerometer"]["misalignment_rad"] = {
            k: float(v) for k, v in d["accelerometer"]["misalignment_rad"].items()
        }
        atomic_write_text(path, tomli_w.dumps(d))


def accelerometer_norm_residuals(intervals: list[StaticInterval], gravity: float = GRAVITY_MAGNITUDE) -> np.ndarray:
    """|mean acc| − g of each static interval (m/s²): the quality of a factory calibration."""
    return np.linalg.norm(np.array([iv.acc_mean for iv in intervals]), axis=1) - gravity


_ACC_MISALIGNMENT = ("yz", "zy", "zx")
_GYRO_MISALIGNMENT = ("yz", "zy", "xz", "zx", "xy", "yx")


@dataclass
class ImuIntrinsics:
    """The intrinsics read back from a ``calibrate imu`` TOML."""

    accelerometer: AccelerometerModel
    gyroscope: GyroscopeModel
    unit: str | None = None

    def apply(self, acc_raw: np.ndarray, gyro_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated accelerometer and gyroscope readings from raw ones."""
        return self.accelerometer.apply(acc_raw), self.gyroscope.apply(gyro_raw)


def load_imu_intrinsics(path) -> ImuIntrinsics:
    """Read a TOML written by :meth:`ImuIntrinsicCalibration.save`; errors name the file and field."""
    import tomllib
    from pathlib import Path

    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{path}: IMU calibration file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"{path}: not valid TOML ({e})") from None

    def vec(table: dict, key: str, where: str, n: int) -> np.ndarray:
        if key not in table:
            raise CalibrationError(f"{path}: missing {where}.{key}; write the file with gaitsam calibrate imu")
        v = np.asarray(table[key], dtype=float)
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise CalibrationError(f"{path}: {where}.{key} must be {n} finite numbers, got {table[key]!r}")
        return v

    try:
        acc, gyro = doc["accelerometer"], doc["gyroscope"]
        acc_mis = [acc["misalignment_rad"][k] for k in _ACC_MISALIGNMENT]
        gyro_mis = [gyro["misalignment_rad"][k] for k in _GYRO_MISALIGNMENT]
    except (KeyError, TypeError) as e:
        raise CalibrationError(f"{path}: missing field {e}; write the file with gaitsam calibrate imu") from None
    return ImuIntrinsics(
        accelerometer=AccelerometerModel(
            misalignment=np.asarray(acc_mis, dtype=float),
            scale=vec(acc, "scale", "accelerometer", 3),
            bias=vec(acc, "bias", "accelerometer", 3),
        ),
        gyroscope=GyroscopeModel(
            misalignment=np.asarray(gyro_mis, dtype=float),
            scale=vec(gyro, "scale", "gyroscope", 3),
            bias=vec(gyro, "bias", "gyroscope", 3),
        ),
        unit=doc.get("unit"),
    )
