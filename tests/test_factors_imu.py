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
    params = imu.ImuConfig().preintegration_params()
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
    pim = segments.preintegrate(imu.ImuConfig().preintegration_params(), gtsam.imuBias.ConstantBias(), 0.1, 0.4)
    expected = gtsam.Rot3.Expmap(omega * 0.3)
    assert np.allclose(pim.deltaRij().matrix(), expected.matrix(), atol=1e-12)


def test_gap_yields_no_factor():
    t = np.concatenate([np.arange(0.0, 0.3, 0.01), np.arange(0.5, 1.0, 0.01)])
    acc, gyro = constant_motion(t, np.zeros(3), np.zeros(3))
    segments = imu.ImuSegments(t, acc, gyro, max_gap=0.05)
    params = imu.ImuConfig().preintegration_params()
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
    pim = segments.preintegrate(imu.ImuConfig().preintegration_params(), gtsam.imuBias.ConstantBias(), 0.2, 0.3)
    config = imu.ImuConfig(bias_interval=5)
    times = np.arange(0.0, 1.0, 0.05)
    family = imu.ImuFamily(config, ["heel_l"], times, lambda u, k, t0, t1: pim)
    (factor,) = family.transition(3, None).factors  # nodes 3 and 4 share bias block 0
    assert isinstance(factor, gtsam.ImuFactor)
    assert list(factor.keys())[:4] == [
        keys.X("heel_l", 3),
        keys.W("heel_l", 3),
        keys.X("heel_l", 4),
        keys.W("heel_l", 4),
    ]
    values = gtsam.Values()
    values.insert(keys.X("heel_l", 3), gtsam.Pose3(gtsam.Rot3.Expmap(omega * 0.2), np.zeros(3)))
    values.insert(keys.W("heel_l", 3), np.zeros(3))
    values.insert(keys.X("heel_l", 4), gtsam.Pose3(gtsam.Rot3.Expmap(omega * 0.3), np.zeros(3)))
    values.insert(keys.W("heel_l", 4), np.zeros(3))
    values.insert(keys.B("heel_l", 0), gtsam.imuBias.ConstantBias())
    assert factor.error(values) < 1e-12
    # Node 5 starts bias block 1: a random walk over block 0's span (nodes 0 to 5, 0.25 s).
    _, walk = family.transition(4, None).factors
    assert isinstance(walk, gtsam.BetweenFactorConstantBias)
    assert family.variables(5, None) and not family.variables(6, None)
    values.insert(keys.B("heel_l", 1), gtsam.imuBias.ConstantBias(np.full(3, 1e-3 * np.sqrt(0.25)), np.zeros(3)))
    assert walk.error(values) == pytest.approx(1.5, rel=1e-9)


def test_streaming_preintegration_matches_the_batch_preintegration():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 0.5, 0.01) + rng.uniform(-0.001, 0.001, 50)
    acc = np.column_stack([np.sin(8 * t), 9.81 + np.cos(5 * t), 0.3 * t])
    gyro = np.column_stack([np.cos(6 * t), 0.2 * np.sin(3 * t), 0.1 + t])
    params = imu.ImuConfig().preintegration_params()
    bias = gtsam.imuBias.ConstantBias()
    segments = imu.ImuSegments(t, acc, gyro, max_gap=0.05)
    nodes = [0.05, 0.0667, 0.0833, 0.1, 0.2, 0.31]
    stream = imu.StreamingPreintegrator(params, max_gap=0.05)
    i = 0
    for k, t_node in enumerate(nodes):
        while i < t.size and t[i] <= t_node:
            stream.add_sample(t[i], acc[i], gyro[i])
            i += 1
        # On the camera clock the next sample may already be in (here: always one ahead).
        if i < t.size:
            stream.add_sample(t[i], acc[i], gyro[i])
            i += 1
        pim = stream.close_interval(t_node)
        if k == 0:
            assert pim is None  # before the first node there is no interval
        else:
            expected = segments.preintegrate(params, bias, nodes[k - 1], t_node)
            assert pim.deltaTij() == pytest.approx(expected.deltaTij(), abs=1e-12)
            # Both are second-order rules (centred hold vs. midpoint of the interpolant).
            np.testing.assert_allclose(pim.deltaVij(), expected.deltaVij(), atol=2e-4)
            np.testing.assert_allclose(pim.deltaPij(), expected.deltaPij(), atol=2e-5)
            np.testing.assert_allclose(gtsam.Rot3.Logmap(pim.deltaRij().between(expected.deltaRij())), 0.0, atol=2e-4)
        stream.reset(t_node, bias)


def test_streaming_preintegration_refuses_an_interval_with_a_gap():
    params = imu.ImuConfig().preintegration_params()
    stream = imu.StreamingPreintegrator(params, max_gap=0.05)
    stream.add_sample(0.0, np.array([0.0, 9.81, 0.0]), np.zeros(3))
    assert stream.close_interval(0.0) is None
    stream.reset(0.0, gtsam.imuBias.ConstantBias())
    for t in (0.01, 0.02, 0.12, 0.13):  # 100 ms without a sample
        stream.add_sample(t, np.array([0.0, 9.81, 0.0]), np.zeros(3))
    assert stream.close_interval(0.13) is None
    stream.reset(0.13, gtsam.imuBias.ConstantBias())
    stream.add_sample(0.14, np.array([0.0, 9.81, 0.0]), np.zeros(3))
    pim = stream.close_interval(0.15)
    assert pim is not None and pim.deltaTij() == pytest.approx(0.02)
    # The held specific force over 20 ms; standing still it cancels gravity exactly.
    np.testing.assert_allclose(pim.deltaVij(), [0.0, 9.81 * 0.02, 0.0], atol=1e-12)
    still = pim.predict(gtsam.NavState(), gtsam.imuBias.ConstantBias())
    np.testing.assert_allclose(still.velocity(), 0.0, atol=1e-12)
