"""MPU-6050-like IMU error model: raw and intrinsically calibrated streams.

For each sensor (accelerometer, gyroscope) of each unit the raw output is

    y_raw = sat( quant( M x + b + b_w(t) + n ) ),   M = (I + S)(I + A),

with the true signal ``x`` (specific force or angular rate in the IMU frame),
a diagonal scale-factor error ``S``, a small misalignment ``A`` (upper
triangular, the convention of Tedaldi et al. 2014, ICRA, "A robust and easy to
implement method for IMU calibration without external equipments"), a constant
bias ``b``, a bias random walk ``b_w`` and white noise ``n``.

White noise is specified as a density ``σ_c`` (unit/√Hz) and sampled with
``σ_d = σ_c √f_s``, the discretisation GTSAM's preintegration assumes
(``PreintegrationParams`` noise covariances are continuous-time).  The bias random
walk of density ``σ_w`` (unit/s/√Hz) steps by ``σ_w √Δt`` per sample.

Intrinsic calibration (paper Sec. II.B.1) estimates ``M̂, b̂``; the calibrated
stream is ``M̂⁻¹ (y_raw − b̂)``.  ``M̂, b̂`` differ from the truth by configurable
residuals, so a perfect calibration (residuals 0) returns ``x + M⁻¹(b_w + n)``.
MPU-6050 datasheet (InvenSense PS-MPU-6000A rev 3.4): accelerometer noise
400 µg/√Hz, gyroscope 0.005 °/s/√Hz, ±3 % sensitivity tolerance, ±2 % cross-axis,
zero-rate output ±20 °/s, accelerometer zero-g ±80 mg (x, y), 16-bit ADC.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.conventions import DEG2RAD, GRAVITY_MAGNITUDE


@dataclass
class SensorErrorConfig:
    """Errors of one 3-axis sensor (accelerometer in m/s², gyroscope in rad/s).

    Attributes
    ----------
    noise_density : float
        White noise density (unit/√Hz).
    bias_std : float
        Constant (turn-on) bias, per axis (unit).
    bias_walk : float
        Bias random-walk density (unit/s/√Hz).
    scale_std : float
        Scale-factor error per axis (relative).
    misalignment_std_deg : float
        Axis misalignment / cross-axis sensitivity (deg).
    range : float
        Full-scale range (unit); 0 disables saturation.
    bits : int
        ADC resolution over ±range; 0 disables quantisation.
    calibration_bias_residual, calibration_scale_residual, calibration_misalignment_residual_deg : float
        What the intrinsic calibration leaves of each error (unit, relative, deg).
    """

    noise_density: float = 0.0
    bias_std: float = 0.0
    bias_walk: float = 0.0
    scale_std: float = 0.0
    misalignment_std_deg: float = 0.0
    range: float = 0.0
    bits: int = 0
    calibration_bias_residual: float = 0.0
    calibration_scale_residual: float = 0.0
    calibration_misalignment_residual_deg: float = 0.0


@dataclass
class ImuConfig:
    """The IMU of every unit (paper: MPU-6050 at 100 Hz).

    Attributes
    ----------
    rate_hz : float
    stream : str
        What the session's IMU files hold: ``"calibrated"`` (intrinsics removed with the
        calibration's estimate, the default) or ``"raw"`` (sensor output, to test an
        intrinsic calibration).  Both are always in the truth.
    accelerometer, gyroscope : SensorErrorConfig
    """

    rate_hz: float = 100.0
    stream: str = "calibrated"
    accelerometer: SensorErrorConfig | None = None
    gyroscope: SensorErrorConfig | None = None

    def __post_init__(self) -> None:
        if self.accelerometer is None:
            self.accelerometer = SensorErrorConfig()
        if self.gyroscope is None:
            self.gyroscope = SensorErrorConfig()


def mpu6050_accelerometer() -> SensorErrorConfig:
    """Datasheet-typical accelerometer errors (±8 g range)."""
    return SensorErrorConfig(
        noise_density=400e-6 * GRAVITY_MAGNITUDE,
        bias_std=0.4,
        bias_walk=1e-4,
        scale_std=0.01,
        misalignment_std_deg=0.5,
        range=8 * GRAVITY_MAGNITUDE,
        bits=16,
    )


def mpu6050_gyroscope() -> SensorErrorConfig:
    """Datasheet-typical gyroscope errors (±1000 °/s range)."""
    return SensorErrorConfig(
        noise_density=0.005 * DEG2RAD,
        bias_std=3.0 * DEG2RAD,
        bias_walk=1e-5,
        scale_std=0.01,
        misalignment_std_deg=0.5,
        range=1000 * DEG2RAD,
        bits=16,
    )


@dataclass
class SensorIntrinsics:
    """True or estimated intrinsics of one 3-axis sensor: ``y = M x + b``."""

    M: np.ndarray
    b: np.ndarray

    @classmethod
    def draw(cls, config: SensorErrorConfig, rng: np.random.Generator) -> SensorIntrinsics:
        S = np.diag(rng.normal(0.0, config.scale_std, 3))
        A = np.zeros((3, 3))
        iu = np.triu_indices(3, 1)
        A[iu] = rng.normal(0.0, config.misalignment_std_deg * DEG2RAD, 3)
        return cls(M=(np.eye(3) + S) @ (np.eye(3) + A), b=rng.normal(0.0, config.bias_std, 3))

    def estimated(self, config: SensorErrorConfig, rng: np.random.Generator) -> SensorIntrinsics:
        """What an intrinsic calibration returns: the truth up to the configured residuals."""
        S = np.diag(rng.normal(0.0, config.calibration_scale_residual, 3))
        A = np.zeros((3, 3))
        A[np.triu_indices(3, 1)] = rng.normal(0.0, config.calibration_misalignment_residual_deg * DEG2RAD, 3)
        return SensorIntrinsics(
            M=(np.eye(3) + S) @ (np.eye(3) + A) @ self.M,
            b=self.b + rng.normal(0.0, config.calibration_bias_residual, 3),
        )

    def correct(self, y_raw: np.ndarray) -> np.ndarray:
        """``M⁻¹ (y − b)`` row-wise."""
        return np.linalg.solve(self.M, (np.asarray(y_raw) - self.b).T).T


@dataclass
class SensorOutput:
    """One sensor's simulated streams and their truth (all ``(N, 3)``)."""

    raw: np.ndarray
    calibrated: np.ndarray
    white_noise: np.ndarray
    bias_walk: np.ndarray
    saturated: np.ndarray  # bool (N, 3)
    true_intrinsics: SensorIntrinsics
    estimated_intrinsics: SensorIntrinsics


def simulate_sensor(
    x: np.ndarray,
    rate_hz: float,
    config: SensorErrorConfig,
    rng: np.random.Generator,
    intrinsics: SensorIntrinsics | None = None,
) -> SensorOutput:
    """Raw and calibrated output of one 3-axis sensor whose true input is ``x`` (N, 3).

    ``intrinsics``, when given, is the sensor's true ``M, b`` (the same sensor in another
    recording, e.g. a calibration recording of a trial's IMU); otherwise they are drawn.
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    dt = 1.0 / rate_hz
    true = SensorIntrinsics.draw(config, rng) if intrinsics is None else intrinsics
    estimated = true.estimated(config, rng)
    white = rng.normal(0.0, config.noise_density * np.sqrt(rate_hz), (n, 3))
    steps = rng.normal(0.0, config.bias_walk * np.sqrt(dt), (n, 3))
    walk = np.cumsum(steps, axis=0) - steps[0]
    y = x @ true.M.T + true.b + walk + white
    if config.bits > 0 and config.range > 0:
        lsb = 2.0 * config.range / 2**config.bits
        y = np.round(y / lsb) * lsb
    saturated = np.zeros((n, 3), dtype=bool)
    if config.range > 0:
        saturated = np.abs(y) > config.range
        y = np.clip(y, -config.range, config.range)
    return SensorOutput(
        raw=y,
        calibrated=estimated.correct(y),
        white_noise=white,
        bias_walk=walk,
        saturated=saturated,
        true_intrinsics=true,
        estimated_intrinsics=estimated,
    )
