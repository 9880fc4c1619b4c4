"""Treadmill stance family: the zero-velocity detector and the belt-velocity factor."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gaitsam.factors import keys
from gaitsam.factors.stance import StanceConfig, StanceFamily, in_stance

from gaitsam.config import ConfigError
from gaitsam.conventions import GRAVITY_MAGNITUDE

RNG = np.random.default_rng(5)


def still_foot(n: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """A foot at rest on the belt (an inertial frame): specific force = −g, tilted; small noise."""
    R = gtsam.Rot3.Expmap(np.array([0.2, -0.1, 0.4])).matrix()
    acc = np.tile(R.T @ np.array([0.0, GRAVITY_MAGNITUDE, 0.0]), (n, 1)) + RNG.normal(0.0, 0.05, (n, 3))
    return acc, RNG.normal(0.0, 0.05, (n, 3))


def test_the_detector_finds_a_foot_at_rest_and_not_a_swinging_one():
    config = StanceConfig()
    acc, gyro = still_foot()
    assert in_stance(acc, gyro, config)
    swing = gyro.copy()
    swing[3] = [0.0, 0.0, 4.0]  # one sample of a heel rotating at 4 rad/s
    assert not in_stance(acc, swing, config)
    push_off = acc.copy()
    push_off[-1] *= 1.4  # 40 % more than gravity: the foot accelerating
    assert not in_stance(push_off, gyro, config)
    assert not in_stance(acc[:1], gyro[:1], config)  # one sample is no window


def test_stance_puts_the_belt_velocity_on_the_heel_and_nothing_in_swing():
    times = np.arange(10) / 60.0
    acc, gyro = still_foot()
    moving = gyro + np.array([0.0, 0.0, 3.0])
    samples = {"heel_r": (acc, gyro), "heel_l": (acc, moving)}
    family = StanceFamily(
        StanceConfig(enabled=True), ["sacrum", "heel_r", "heel_l"], times, lambda u, t0, t1: samples[u], belt_speed=1.2
    )
    (factor,) = family.node(4, None).factors
    assert list(factor.keys()) == [keys.W("heel_r", 4)]
    values = gtsam.Values()
    values.insert(keys.W("heel_r", 4), np.array([-1.2, 0.0, 0.0]))
    assert factor.error(values) == pytest.approx(0.0, abs=1e-20)
    values.update(keys.W("heel_r", 4), np.array([-1.2, 0.05, 0.0]))  # rising by 5 cm/s: one σ
    assert factor.error(values) == pytest.approx(0.5, rel=1e-9)
    assert family.stance_nodes == 1
    # Overground there is no belt: the family adds nothing, unless asked for the heels'
    # zero-velocity update (a heel at rest has zero velocity).
    still = lambda u, t0, t1: (acc, gyro)  # noqa: E731
    assert StanceFamily(StanceConfig(enabled=True), ["heel_r"], times, still, None).node(4, None).factors == []
    overground = StanceFamily(StanceConfig(enabled=True, overground=True), ["heel_r"], times, still, None)
    np.testing.assert_array_equal(overground.velocity, 0.0)
    (zupt,) = overground.node(4, None).factors
    assert list(zupt.keys()) == [keys.W("heel_r", 4)]


def test_stance_config_is_validated():
    with pytest.raises(ConfigError, match=r"stance\.velocity_sigma_mps"):
        StanceConfig(velocity_sigma_mps=0.0)
    with pytest.raises(ConfigError, match=r"stance\.enabled"):
        StanceConfig(enabled="yes")


def test_heels_held_over_the_belt_on_every_node_with_their_own_spread_per_axis():
    """``heel_velocity_sigma_mps``: a zero-mean velocity on each heel, stance or swing, on a treadmill only."""
    times = np.arange(10) / 60.0
    acc, gyro = still_foot()
    swinging = lambda u, t0, t1: (acc, gyro + np.array([0.0, 0.0, 3.0]))  # noqa: E731
    config = StanceConfig(enabled=True, heel_velocity_sigma_mps=[1.4, 0.75, 0.3])
    family = StanceFamily(config, ["sacrum", "heel_r", "heel_l"], times, swinging, belt_speed=1.2)
    factors = family.node(3, None).factors
    assert sorted(tuple(f.keys()) for f in factors) == sorted([(keys.W("heel_r", 3),), (keys.W("heel_l", 3),)])
    for f in factors:
        (key,) = f.keys()
        for axis, sigma in enumerate((1.4, 0.75, 0.3)):
            values = gtsam.Values()
            values.insert(key, sigma * np.eye(3)[axis])  # one σ along one axis: error ½
            assert f.error(values) == pytest.approx(0.5, rel=1e-9)
    # Overground (no belt) nothing holds the heels.
    overground = StanceFamily(config, ["heel_r", "heel_l"], times, swinging, belt_speed=None)
    assert overground.node(3, None).factors == []
    for bad in ([1.0, 0.5], [1.0, 0.0, 0.3], [1.0, float("nan"), 0.3]):
        with pytest.raises(ConfigError, match=r"stance\.heel_velocity_sigma_mps"):
            StanceConfig(heel_velocity_sigma_mps=bad)
