"""IMU preintegration between node times that do not line up with the samples."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest
from gaitsam.factors import imu, keys

from gaitsam.conventions import GRAVITY


def constant_motion(t: np.ndarray, omega: np.ndarray, acc_world: np.ndarray):
    """IMU readings of a body spinning at ``omega`` (body frame) and accelerating at
    ``acc_world``, starting at identity: gyro = ω, f = Rᵀ(a − g)."""
    gyro = np.tile(omega, (t.size, 1))
    acc = np.stack([gtsam.Rot3.Expmap(omega * ti).matrix().T @ (acc_world - GRAVITY) for ti in t])
    return acc, gyro


def test_sample_intervals_are_centred():
    start, end = imu.sample_intervals(np.array([0.0, 0.01, 0.02]))
    assert np.allclose(start, [-0.005, 0.005, 0.015])
    assert np.allclose(end, [0.005, 0.015, 0.025])


def test_preintegration_splits_samples_at_node_times():
    """Jittered 100 Hz samples against 60 Hz nodes: the pieces compose to the whole."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 1.0, 0.01) + rng.normal(0.0, 0.001, 100)
    omega = np.array([0.0, 0.0, 0.0])
    acc, gyro = constant_motion(t, omega, np.array([1.0, 0.0, 0.0]))
    segments = imu.ImuSegments(t, acc, gyro)
    params = imu.preintegration_params(imu.ImuNoise())
    bias = gtsam.imuBias.ConstantBias()
    nodes = np.arange(0.1, 0.9, 1.0 / 60.0)
    total_dt = 0.0
    state = gtsam.NavState(gtsam.Pose3(), np.zeros(3))
    for t0, t1 in itertools.pairwise(nodes):
        pim = segments.preintegrate(params, bias, t0, t1)
        assert pim is not None
        assert pim.deltaTij() == pytest.approx(t1 - t0, abs=1e-12)
        total_dt += pim.deltaTij()
        state = pim.predict(state, bias)
    assert total_dt == pytest.approx(nodes[-1] - nodes[0], abs=1e-9)
    T = nodes[-1] - nodes[0]
    # Constant world acceleration of 1 m/s² along X from rest.
    assert state.velocity() == pytest.approx([T, 0.0, 0.0], abs=1e-9)
    assert state.pose().translation() == pytest.approx([0.5 * T**2, 0.0, 0.0], abs=1e-9)


def test_preintegration_of_a_constant_rotation_rate():
    t = np.arange(0.0, 0.5, 0.01)
    omega = np.array([0.3, -1.2, 2.0])
    acc, gyro = constant_motion(t, omega, np.zeros(3))
    segments = imu.ImuSegments(t, acc, gyro)
    pim = segments.preintegrate(imu.preintegration_params(imu.ImuNoise()), gtsam.imuBias.ConstantBias(), 0.1, 0.4)
    expected = gtsam.Rot3.Expmap(omega * 0.3)
    assert np.allclose(pim.deltaRij().matrix(), expected.matrix(), atol=1e-12)


def test_gap_yields_no_factor():
    t = np.concatenate([np.arange(0.0, 0.3, 0.01), np.arange(0.5, 1.0, 0.01)])
    acc, gyro = constant_motion(t, np.zeros(3), np.zeros(3))
    segments = imu.ImuSegments(t, acc, gyro, max_gap=0.05)
    params = imu.preintegration_params(imu.ImuNoise())
    bias = gtsam.imuBias.ConstantBias()
    assert segments.preintegrate(params, bias, 0.1, 0.2) is not None
    assert segments.preintegrate(params, bias, 0.25, 0.55) is None
    assert segments.preintegrate(params, bias, 0.6, 0.7) is not None
    assert segments.preintegrate(params, bias, 0.9, 1.2) is None  # past the end of the stream


def test_imu_factor_is_zero_on_the_true_states():
    t = np.arange(0.0, 1.0, 0.01)
    omega = np.array([0.0, 0.5, 0.0])
    acc, gyro = constant_motion(t, omega, np.zeros(3))
    segments = imu.ImuSegments(t, acc, gyro)
    pim = segments.preintegrate(imu.preintegration_params(imu.ImuNoise()), gtsam.imuBias.ConstantBias(), 0.2, 0.3)
    factor = imu.imu_factor("heel_l", 4, 0, pim)
    values = gtsam.Values()
    values.insert(keys.X("heel_l", 4), gtsam.Pose3(gtsam.Rot3.Expmap(omega * 0.2), np.zeros(3)))
    values.insert(keys.W("heel_l", 4), np.zeros(3))
    values.insert(keys.X("heel_l", 5), gtsam.Pose3(gtsam.Rot3.Expmap(omega * 0.3), np.zeros(3)))
    values.insert(keys.W("heel_l", 5), np.zeros(3))
    values.insert(keys.B("heel_l", 0), gtsam.imuBias.ConstantBias())
    assert factor.error(values) < 1e-12
    walk = imu.bias_random_walk_factor("heel_l", 0, 0.5, imu.ImuNoise())
    values.insert(keys.B("heel_l", 1), gtsam.imuBias.ConstantBias(np.full(3, 1e-3 * np.sqrt(0.5)), np.zeros(3)))
    assert walk.error(values) == pytest.approx(1.5, rel=1e-9)
