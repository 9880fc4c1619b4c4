"""IMU preintegration between consecutive nodes of one unit (GTSAM built-in factors).

The unit's NavState at node k is ``(X(u, k), W(u, k))``, the pose and world velocity
of its IMU frame, and its bias ``B(u, j)`` a random walk over bias nodes.  Between
nodes k and k+1 the IMU samples are preintegrated (Forster et al., "On-Manifold
Preintegration for Real-Time Visual-Inertial Odometry", IEEE T-RO 2017) into one
``gtsam.ImuFactor``; consecutive bias nodes get a ``BetweenFactorConstantBias``.

Timing: the 100 Hz IMU and the 60 Hz camera nodes do not line up, and either clock
can jitter or drop samples.  The signal is taken as the piecewise-linear interpolant
of the samples; a node interval is cut at every sample time inside it, and each
piece is integrated with the interpolant's value at its midpoint (the midpoint rule,
second-order accurate, where a plain zero-order hold is first-order and lags by half
a sample).  So the sample straddling a node time contributes to both sides.  Each
sample also "covers" the span to the mid-points of its neighbours (half a period
into a gap or past the ends); an interval that is not covered, i.e. that contains a
gap longer than ``max_gap``, yields no IMU factor (the kinematic link still ties
the two nodes).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from gaitsam.conventions import GRAVITY

from . import keys


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise densities of an MPU-6050-class IMU.

    Attributes
    ----------
    acc_noise_density : float
        m/s²/√Hz (white noise).
    gyro_noise_density : float
        rad/s/√Hz.
    acc_bias_random_walk : float
        m/s³/√Hz.
    gyro_bias_random_walk : float
        rad/s²/√Hz.
    integration_sigma : float
        Integration uncertainty (m/s²/√Hz) for the zero-order-hold approximation.
    """

    acc_noise_density: float = 0.004  # 400 µg/√Hz (MPU-6050 data sheet)
    gyro_noise_density: float = 0.003  # the paper's 0.029 rad/s residual at 100 Hz
    acc_bias_random_walk: float = 1e-3
    gyro_bias_random_walk: float = 1e-4
    integration_sigma: float = 1e-3


def preintegration_params(noise: ImuNoise, gravity: np.ndarray = GRAVITY) -> gtsam.PreintegrationParams:
    """GTSAM preintegration parameters with gaitsam's gravity (R0: Y up)."""
    params = gtsam.PreintegrationParams(np.asarray(gravity, dtype=float))
    params.setAccelerometerCovariance(np.eye(3) * noise.acc_noise_density**2)
    params.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_density**2)
    params.setIntegrationCovariance(np.eye(3) * noise.integration_sigma**2)
    return params


def sample_intervals(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end of the interval each sample holds over (centred zero-order hold).

    The first and last samples hold for half a median period on their open side.
    """
    t = np.asarray(t, dtype=float)
    if t.size == 0:
        return t.copy(), t.copy()
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.01
    mid = 0.5 * (t[1:] + t[:-1])
    start = np.concatenate([[t[0] - 0.5 * period], mid])
    end = np.concatenate([mid, [t[-1] + 0.5 * period]])
    return start, end


@dataclass
class ImuSegments:
    """The IMU samples of one unit cut at node times, ready for preintegration.

    Built once per unit and window; :meth:`preintegrate` then serves any node interval.

    Attributes
    ----------
    t, acc, gyro : arrays
        The samples (IMU clock already shifted onto the camera clock).
    start, end : arrays
        Interval each sample holds over.
    max_gap : float
        Longest tolerated gap between consecutive samples inside a node interval (s).
    """

    t: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    max_gap: float = 0.05

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.acc = np.asarray(self.acc, dtype=float).reshape(-1, 3)
        self.gyro = np.asarray(self.gyro, dtype=float).reshape(-1, 3)
        self.start, self.end = sample_intervals(self.t)
        gaps = np.diff(self.t) > self.max_gap
        # A sample bordering a gap holds only half a nominal period into the gap.
        period = float(np.median(np.diff(self.t))) if self.t.size > 1 else 0.01
        self.end[:-1][gaps] = self.t[:-1][gaps] + 0.5 * period
        self.start[1:][gaps] = self.t[1:][gaps] - 0.5 * period

    def covers(self, t0: float, t1: float) -> bool:
        """True when samples hold over all of ``[t0, t1]`` without a gap."""
        if self.t.size == 0 or t0 < self.start[0] - 1e-9 or t1 > self.end[-1] + 1e-9:
            return False
        i0 = int(np.searchsorted(self.end, t0, side="right"))
        i1 = int(np.searchsorted(self.start, t1, side="left"))
        if i1 <= i0:
            return False
        return bool(np.all(self.start[i0 + 1 : i1] <= self.end[i0 : i1 - 1] + 1e-9))

    def preintegrate(
        self, params: gtsam.PreintegrationParams, bias: gtsam.imuBias.ConstantBias, t0: float, t1: float
    ) -> gtsam.PreintegratedImuMeasurements | None:
        """Preintegrated measurements over ``[t0, t1]``, or None when the samples do not cover it."""
        if t1 <= t0 or not self.covers(t0, t1):
            return None
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        inside = self.t[(self.t > t0) & (self.t < t1)]
        cuts = np.concatenate([[t0], inside, [t1]])
        mid = 0.5 * (cuts[1:] + cuts[:-1])
        acc = np.column_stack([np.interp(mid, self.t, self.acc[:, j]) for j in range(3)])
        gyro = np.column_stack([np.interp(mid, self.t, self.gyro[:, j]) for j in range(3)])
        for a, w, dt in zip(acc, gyro, np.diff(cuts)):
            if dt > 1e-12:
                pim.integrateMeasurement(a, w, dt)
        return pim


def imu_factor(unit: str, k: int, bias_node: int, pim: gtsam.PreintegratedImuMeasurements) -> gtsam.ImuFactor:
    """``ImuFactor`` between the NavStates of ``unit`` at nodes k and k+1."""
    return gtsam.ImuFactor(
        keys.X(unit, k), keys.W(unit, k), keys.X(unit, k + 1), keys.W(unit, k + 1), keys.B(unit, bias_node), pim
    )


def bias_random_walk_factor(unit: str, j: int, dt: float, noise: ImuNoise) -> gtsam.BetweenFactorConstantBias:
    """Random walk between bias nodes j and j+1, ``dt`` seconds apart."""
    sigmas = np.concatenate(
        [np.full(3, noise.acc_bias_random_walk), np.full(3, noise.gyro_bias_random_walk)]
    ) * np.sqrt(max(dt, 1e-6))
    return gtsam.BetweenFactorConstantBias(
        keys.B(unit, j), keys.B(unit, j + 1), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    )


def bias_prior_factor(unit: str, j: int, acc_sigma: float, gyro_sigma: float) -> gtsam.PriorFactorConstantBias:
    """Prior on a unit's bias (zero mean: the streams are intrinsically calibrated)."""
    sigmas = np.concatenate([np.full(3, acc_sigma), np.full(3, gyro_sigma)])
    return gtsam.PriorFactorConstantBias(
        keys.B(unit, j), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    )
