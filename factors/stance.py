"""Treadmill stance family: during stance a heel unit moves with the belt.

On a treadmill the foot in mid-stance rests on the belt, which runs backwards along
R0's X (the walking direction) at the session's belt speed: the heel unit's velocity
is then ``(−v_belt, 0, 0)``, with no vertical and no sideways motion.  Overground
(no belt speed) it would be zero, the zero-velocity update of foot-mounted inertial
navigation; that is off unless ``overground = true`` (not measured: the simulated trials
are all on a treadmill), so that the family, on by default, leaves overground sessions
exactly as they were.  Contact is detected from the unit's own signals, as a zero-velocity
detector does: over the last ``window_s`` before the node, the gyroscope stays below
``gyro_threshold_rad_s`` and the specific force's magnitude within
``acc_tolerance_mps2`` of gravity (the belt's constant velocity is an inertial frame,
so the test is the same on a treadmill and overground).  The window ends at the node,
so that offline and online detect the same stance.

The factor is GTSAM's built-in ``PriorFactorVector`` on the unit's velocity ``W(u, k)``;
where the heel is not detected in stance it adds nothing.

On a treadmill the family also keeps the subject over the belt: the pelvis unit's
velocity in R0 is zero on average (``pelvis_velocity_sigma_mps`` per node, the spread
of a walking pelvis's velocity about its mean, ~0.11–0.15 m/s per axis in the
simulated ``paper2021`` trials).  The IMUs alone observe neither the absolute position
nor the absolute velocity: without cameras (or through a long outage) the pelvis
would drift as the integral of the initial velocity's error, and its covariance would
be unbounded.  Between a camera outage's
edges it is what keeps the heel from drifting: the IMU alone integrates its velocity
error, the kinematic chain only ties it to the leg.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gaitsam.config import ConfigError, check_bool, check_positive_fields
from gaitsam.conventions import GRAVITY_MAGNITUDE

from . import keys
from .adapter import Bundle
from .family import Family


@dataclass
class StanceConfig:
    """``[stance]``: the heel units' velocity during detected stance.

    Attributes
    ----------
    enabled
        On by default: it acts on treadmill sessions (belt speed set) only, unless
        ``overground``.  Measured by ``scripts/bench_outage.py`` (seeds 1–5, held out
        21–23): with both cameras the batch is unchanged (within 0.003°), through a 5 s
        outage of both cameras the fixed-lag smoother's pelvis stays within ~1 cm instead
        of drifting ~10 cm, and without cameras it keeps the fixed-lag estimate from
        drifting away (~100 m in 30 s) and the batch's marginals from being singular, at
        0.4–0.55° of the batch's IMU-only angles.
    units
        The units on a foot.
    overground
        Also the zero-velocity update of the heels on sessions without a belt speed.
    velocity_sigma_mps
        How far the unit's velocity may be from the belt's in stance (per axis): the
        foot rolls over heel and toe, and soft tissue moves the unit on the heel.
    gyro_threshold_rad_s, acc_tolerance_mps2, window_s
        The zero-velocity detector: largest angular rate, largest deviation of the
        specific force's magnitude from gravity, over the window before the node.
    pelvis_unit, pelvis_velocity_sigma_mps
        On a treadmill (belt speed set): the unit whose velocity in R0 is held near zero
        on every node, and how far from it (per axis, per node).
    heel_velocity_sigma_mps
        On a treadmill, the heel units (``units``) held over the belt as the pelvis is: their
        velocity in R0 is zero on average, with this spread along X, Y and Z (per node; the
        simulated ``paper2021`` heels: ~1.4, 0.74 and 0.31 m/s).  None: off.
    """

    enabled: bool = True
    overground: bool = False
    units: list = field(default_factory=lambda: ["heel_r", "heel_l"])
    velocity_sigma_mps: float = 0.05
    gyro_threshold_rad_s: float = 0.8
    acc_tolerance_mps2: float = 1.5
    window_s: float = 0.06
    pelvis_unit: str = "sacrum"
    pelvis_velocity_sigma_mps: float = 0.15
    heel_velocity_sigma_mps: list | None = None

    def __post_init__(self) -> None:
        check_bool("stance.enabled", self.enabled)
        check_bool("stance.overground", self.overground)
        check_positive_fields(
            self,
            (
                "velocity_sigma_mps",
                "gyro_threshold_rad_s",
                "acc_tolerance_mps2",
                "window_s",
                "pelvis_velocity_sigma_mps",
            ),
            "stance.",
        )
        self.units = [str(u) for u in self.units]
        self.pelvis_unit = str(self.pelvis_unit)
        if self.heel_velocity_sigma_mps is not None:
            sigmas = np.asarray(self.heel_velocity_sigma_mps, dtype=float)
            if sigmas.shape != (3,) or not np.all(np.isfinite(sigmas) & (sigmas > 0)):
                raise ConfigError(
                    f"stance.heel_velocity_sigma_mps = {self.heel_velocity_sigma_mps!r}: give three positive "
                    "numbers (m/s along R0's X, Y and Z), e.g. [1.4, 0.75, 0.3], or leave it out"
                )
            self.heel_velocity_sigma_mps = sigmas.tolist()


def in_stance(acc: np.ndarray, gyro: np.ndarray, config: StanceConfig) -> bool:
    """True when samples ``acc``, ``gyro`` (n, 3) (at least two) are those of a foot at rest."""
    if len(acc) < 2:
        return False
    still = np.max(np.linalg.norm(gyro, axis=1)) < config.gyro_threshold_rad_s
    level = np.max(np.abs(np.linalg.norm(acc, axis=1) - GRAVITY_MAGNITUDE)) < config.acc_tolerance_mps2
    return bool(still and level)


def holds_pelvis_over_belt(config: StanceConfig, belt_speed, pelvis_units: Sequence[str]) -> bool:
    """Whether the family holds ``config.pelvis_unit``'s velocity over the belt at every node.

    True on a treadmill (a positive ``belt_speed``) with the family on and its pelvis unit
    among ``pelvis_units``.  Without cameras this factor is what makes the system well
    posed: overground, nothing but the start's priors holds the pelvis's velocity.
    """
    on_treadmill = belt_speed is not None and belt_speed > 0
    return bool(config.enabled and on_treadmill and config.pelvis_unit in pelvis_units)


class StanceFamily(Family):
    """The belt's velocity on every heel unit detected in stance.

    Parameters
    ----------
    config : StanceConfig
    units : sequence of str
        The problem's units with an IMU (those of ``config.units`` among them are used).
    pelvis_units : sequence of str
        The problem's units with a velocity variable (all placed units): on a treadmill
        ``config.pelvis_unit`` among them is held over the belt.
    times : indexable of float
        Node times (camera clock).
    samples : callable
        ``(unit, t0, t1) → (acc, gyro)``: the unit's samples in ``[t0, t1]`` (camera clock).
    belt_speed : float or None
        The session's belt speed (m/s); None overground.

    Attributes
    ----------
    stance_nodes : int
        (node, unit) pairs found in stance so far.
    pelvis_nodes : int
        Nodes whose pelvis velocity was held over the belt so far.
    """

    name = "stance"

    def __init__(
        self,
        config: StanceConfig,
        units: Sequence[str],
        times,
        samples: Callable,
        belt_speed,
        pelvis_units: Sequence[str] = (),
    ) -> None:
        self.config = config
        on_treadmill = belt_speed is not None and belt_speed > 0
        self.units = [u for u in units if u in config.units] if on_treadmill or config.overground else []
        self.times = times
        self.samples = samples
        self.velocity = np.array([-(belt_speed or 0.0), 0.0, 0.0])
        self.noise = gtsam.noiseModel.Isotropic.Sigma(3, config.velocity_sigma_mps)
        self.pelvis = config.pelvis_unit if holds_pelvis_over_belt(config, belt_speed, pelvis_units) else None
        self.pelvis_noise = gtsam.noiseModel.Isotropic.Sigma(3, config.pelvis_velocity_sigma_mps)
        self.over_belt = [u for u in self.units if on_treadmill and config.heel_velocity_sigma_mps is not None]
        if self.over_belt:
            self.heel_noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(config.heel_velocity_sigma_mps))
        self.stance_nodes = 0
        self.pelvis_nodes = 0

    def node(self, k: int, values) -> Bundle:
        t = float(self.times[k])
        out = Bundle()
        for u in self.units:
            acc, gyro = self.samples(u, t - self.config.window_s, t)
            if in_stance(acc, gyro, self.config):
                out.factors.append(gtsam.PriorFactorVector(keys.W(u, k), self.velocity, self.noise))
                self.stance_nodes += 1
        if self.pelvis is not None:
            out.factors.append(gtsam.PriorFactorVector(keys.W(self.pelvis, k), np.zeros(3), self.pelvis_noise))
            self.pelvis_nodes += 1
        for u in self.over_belt:
            # In stance or in swing, a foot on a treadmill stays over the belt on average.
            out.factors.append(gtsam.PriorFactorVector(keys.W(u, k), np.zeros(3), self.heel_noise))
        return out
