"""IMU family: preintegration between consecutive nodes of one unit, and its bias (GTSAM built-ins).

The unit's NavState at node k is ``(X(u, k), W(u, k))``, the pose and world velocity
of its IMU frame, and its bias ``B(u, j)`` a random walk over blocks of
``bias_interval`` nodes.  Between nodes k and k+1 the IMU samples are preintegrated
(Forster et al., "On-Manifold Preintegration for Real-Time Visual-Inertial
Odometry", IEEE T-RO 2017) into one ``gtsam.ImuFactor``; consecutive bias blocks get
a ``BetweenFactorConstantBias``, the first block of a problem the calibration's prior.

Timing: the 100 Hz IMU and the 60 Hz camera nodes do not line up, and either clock
can jitter or drop samples.  Offline (:class:`ImuSegments`) the signal is taken as
the piecewise-linear interpolant of the samples; a node interval is cut at every
sample time inside it, and each piece is integrated with the interpolant's value at
its midpoint (the midpoint rule, second-order accurate, where a plain zero-order hold
is first-order and lags by half a sample).  Online (:class:`StreamingPreintegrator`)
the samples after a node may not have arrived yet, so each sample holds over the
span to the mid-points of its neighbours.  Either way an interval with a gap longer
than ``max_gap_s`` yields no IMU factor (the kinematic link still ties the nodes).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from gaitsam.config import check_bool, check_count, check_positive_fields
from gaitsam.conventions import GRAVITY

from . import keys
from .adapter import Bundle
from .family import Blocks, Family


@dataclass
class ImuConfig:
    """``[imu]``: preintegration noise (continuous-time densities, SI) and the bias model.

    Attributes
    ----------
    enabled
        Use the IMU at all (off: markers, kinematics and priors alone).
    acc_noise_density, gyro_noise_density
        White noise, m/s²/√Hz and rad/s/√Hz.  Far above an MPU-6050's: at the heel the
        zero-order hold of 100 Hz samples over a 60 Hz node interval, not the sensor,
        dominates the error.
    acc_bias_random_walk, gyro_bias_random_walk
        m/s³/√Hz and rad/s²/√Hz.
    integration_sigma
        Integration uncertainty (m/s²/√Hz) of the hold approximation.
    max_gap_s
        Longest tolerated gap between samples inside a node interval.
    bias_interval
        Nodes per bias variable (1: a bias per node).
    acc_bias_prior_sigma, gyro_bias_prior_sigma
        Prior on the first bias of a problem (m/s², rad/s): the streams are
        intrinsically calibrated.
    """

    enabled: bool = True
    acc_noise_density: float = 0.02
    gyro_noise_density: float = 0.005
    acc_bias_random_walk: float = 1e-3
    gyro_bias_random_walk: float = 1e-4
    integration_sigma: float = 1e-3
    max_gap_s: float = 0.05
    bias_interval: int = 30
    acc_bias_prior_sigma: float = 0.2
    gyro_bias_prior_sigma: float = 0.02

    def __post_init__(self) -> None:
        check_bool("imu.enabled", self.enabled)
        check_positive_fields(
            self,
            (
                "acc_noise_density",
                "gyro_noise_density",
                "acc_bias_random_walk",
                "gyro_bias_random_walk",
                "integration_sigma",
                "max_gap_s",
                "acc_bias_prior_sigma",
                "gyro_bias_prior_sigma",
            ),
            "imu.",
        )
        check_count("imu.bias_interval", self.bias_interval)

    def preintegration_params(self, gravity: np.ndarray = GRAVITY) -> gtsam.PreintegrationParams:
        """GTSAM preintegration parameters with gaitsam's gravity (R0: Y up)."""
        params = gtsam.PreintegrationParams(np.asarray(gravity, dtype=float))
        params.setAccelerometerCovariance(np.eye(3) * self.acc_noise_density**2)
        params.setGyroscopeCovariance(np.eye(3) * self.gyro_noise_density**2)
        params.setIntegrationCovariance(np.eye(3) * self.integration_sigma**2)
        return params

    def bias_walk_sigmas(self, dt: float) -> np.ndarray:
        """σ of a bias random walk over ``dt`` seconds: [acc × 3, gyro × 3]."""
        walk = np.concatenate([np.full(3, self.acc_bias_random_walk), np.full(3, self.gyro_bias_random_walk)])
        return walk * np.sqrt(max(dt, 1e-6))

    def bias_prior_sigmas(self) -> np.ndarray:
        return np.concatenate([np.full(3, self.acc_bias_prior_sigma), np.full(3, self.gyro_bias_prior_sigma)])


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


class StreamingPreintegrator:
    """One unit's IMU preintegration between consecutive nodes, fed sample by sample.

    The same centred zero-order hold as :class:`gaitsam.factors.imu.ImuSegments`: each
    sample holds from the mid-point to its predecessor to the mid-point to its
    successor, and the sample straddling a node time is cut there.  Samples are
    buffered until a node closes the interval, because on the camera clock an IMU
    sample can arrive before the camera frame it precedes is due (a positive
    ``imu_to_camera_offset``).  When the newest sample is older than the node, it
    holds up to the node time.  A gap longer than ``max_gap`` between samples, or
    since the last sample at a node, breaks the interval: that interval yields no IMU
    factor (the kinematic link still ties the nodes).

    Parameters
    ----------
    params : gtsam.PreintegrationParams
    max_gap : float
        Longest tolerated gap between samples (s).
    """

    def __init__(self, params: gtsam.PreintegrationParams, max_gap: float) -> None:
        self.params = params
        self.max_gap = float(max_gap)
        self.pim = gtsam.PreintegratedImuMeasurements(params)
        self._samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._integrated_to: float | None = None  # None: before the first node
        self._period = 0.01

    @property
    def period(self) -> float:
        """The stream's sample period (s), a running mean of the intervals received."""
        return self._period

    def add_sample(self, t: float, acc: np.ndarray, gyro: np.ndarray) -> None:
        """Take one sample (t on the camera clock, after the previous sample)."""
        t = float(t)
        if self._samples:
            dt = t - self._samples[-1][0]
            if dt <= 0.0:
                return  # a repeated or out-of-order timestamp carries no interval
            if dt <= self.max_gap:
                self._period = 0.9 * self._period + 0.1 * dt
        self._samples.append((t, np.asarray(acc, dtype=float), np.asarray(gyro, dtype=float)))

    def _hold(self, i: int) -> tuple[float, float]:
        """The interval sample i holds over (end +inf for the newest sample)."""
        t_i = self._samples[i][0]
        half = 0.5 * self._period
        if i == 0:
            start = -np.inf
        else:
            t_prev = self._samples[i - 1][0]
            start = t_i - half if t_i - t_prev > self.max_gap else 0.5 * (t_prev + t_i)
        if i == len(self._samples) - 1:
            end = np.inf
        else:
            t_next = self._samples[i + 1][0]
            end = t_i + half if t_next - t_i > self.max_gap else 0.5 * (t_i + t_next)
        return start, end

    def close_interval(self, t_node: float) -> gtsam.PreintegratedImuMeasurements | None:
        """Integrate up to the node time; the interval's measurements, or None when not covered."""
        if self._integrated_to is None or not self._samples:
            return None
        t0 = self._integrated_to
        covered_to = t0
        broken = False
        used = 0
        for i in range(len(self._samples)):
            start, end = self._hold(i)
            if start >= t_node:
                break
            a, b = max(start, t0), min(end, t_node)
            if a > covered_to + 1e-9:
                broken = True  # a gap inside the interval
            if b > a:
                _, acc, gyro = self._samples[i]
                self.pim.integrateMeasurement(acc, gyro, b - a)
                covered_to = max(covered_to, b)
            if end <= t_node:
                used = i  # fully used: older samples can go
        if t_node - self._samples[-1][0] > self.max_gap:
            broken = True  # the newest sample is too old to hold up to the node
        # Keep the last fully used sample: it bounds the hold of its successor.
        for _ in range(used):
            self._samples.popleft()
        self._integrated_to = float(t_node)
        if broken or self.pim.deltaTij() <= 0.0:
            return None
        return self.pim

    def reset(self, t_node: float, bias: gtsam.imuBias.ConstantBias) -> None:
        """Start the next interval at ``t_node``, integrating with ``bias``."""
        self.pim = gtsam.PreintegratedImuMeasurements(self.params, bias)
        self._integrated_to = float(t_node)


class ImuFamily(Family):
    """IMU preintegration between consecutive nodes, bias random walk and bias prior.

    Parameters
    ----------
    config : ImuConfig
    units : sequence of str
        Units with an IMU stream.
    times : indexable of float
        Node times (camera clock).
    preintegrated : callable
        ``(unit, k, t0, t1) → PreintegratedImuMeasurements or None``: the unit's
        samples between nodes k and k+1 (:class:`ImuSegments` offline, the stream's
        :class:`StreamingPreintegrator` online).
    """

    name = "imu"

    def __init__(
        self,
        config: ImuConfig,
        units: Sequence[str],
        times,
        preintegrated: Callable,
    ) -> None:
        self.config = config
        self.units = tuple(units)
        self.times = times
        self.preintegrated = preintegrated
        self.blocks = Blocks(times, interval_nodes=config.bias_interval)
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas(config.bias_prior_sigmas())

    def bias_key(self, unit: str, k: int) -> int:
        return keys.B(unit, self.blocks.of(k))

    def variables(self, k: int, values, first: bool = False) -> dict:
        if not (first or self.blocks.starts(k)):
            return {}
        return {self.bias_key(u, k): gtsam.imuBias.ConstantBias() for u in self.units}

    def transition(self, k: int, values) -> Bundle:
        out = Bundle()
        t0, t1 = float(self.times[k]), float(self.times[k + 1])
        j0, j1 = self.blocks.of(k), self.blocks.of(k + 1)
        for u in self.units:
            pim = self.preintegrated(u, k, t0, t1)
            if pim is not None:
                out.factors.append(
                    gtsam.ImuFactor(keys.X(u, k), keys.W(u, k), keys.X(u, k + 1), keys.W(u, k + 1), keys.B(u, j0), pim)
                )
            if j1 != j0:
                # The walk over the block's real span, from its first node to the next block's
                # (not a mean node period: a live stream cannot know it in advance).
                dt = t1 - float(self.times[j0 * self.config.bias_interval])
                noise = gtsam.noiseModel.Diagonal.Sigmas(self.config.bias_walk_sigmas(dt))
                out.factors.append(
                    gtsam.BetweenFactorConstantBias(keys.B(u, j0), keys.B(u, j1), gtsam.imuBias.ConstantBias(), noise)
                )
        return out

    def anchor(self, k0: int, values) -> Bundle:
        return Bundle(
            factors=[
                gtsam.PriorFactorConstantBias(self.bias_key(u, k0), gtsam.imuBias.ConstantBias(), self._prior_noise)
                for u in self.units
            ]
        )
