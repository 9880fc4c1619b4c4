"""Online factor-graph smoothers (isam2, fixed-lag) against the simulator's truth.

Behaviour, not speed: latency is measured by ``scripts/bench_online.py``.
"""

from __future__ import annotations

import copy

import gtsam
import numpy as np
import pytest
from gaitsam.factors import imu as imu_factors
from gaitsam.factors import keys, kinematic

from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.incremental import (
    FixedLagSmoother,
    Isam2Smoother,
    OnlineSettings,
    StreamingPreintegrator,
    linearized_factor,
)
from gaitsam.estimators.registry import make_estimator
from gaitsam.estimators.smoother import SmootherConfig
from gaitsam.gait.metrics import joint_errors
from gaitsam.model import LowerLimbModel
from gaitsam.session import CameraFrame, ImuSample
from gaitsam.sim import simulate_session

# The ideal preset has no soft-tissue artefact: a tight kinematic link is the right
# model there.  A livelier motion prior suits filtering (the newest node is predicted
# from the motion model alone).  On noiseless data the c1 prior only biases: it is kept
# at its former weight (15° per node at 60 nodes/s, the ideal cameras sharing nodes).
IDEAL_CONFIG = dict(
    mean_angle_sigma_deg=15.0,
    motion_angular_density=50.0,
    motion_translation_density=2.0,
    link_rotation_sigma_deg=0.5,
    link_position_sigma_m=0.001,
)


@pytest.fixture(scope="module")
def ideal_session():
    return simulate_session("ideal", duration=3.0, seed=1)


def _errors(session, t, q):
    offset = float(session.truth.sensors.get("imu_to_camera_offset", 0.0))
    return joint_errors(t - offset, q, session.truth.t, session.truth.q, skip_s=1.0)


@pytest.fixture(scope="module")
def fixed_lag_run(ideal_session):
    estimator = FixedLagSmoother(SmootherConfig(**IDEAL_CONFIG))
    stream = estimator.online(ideal_session)
    returned = []
    n_frames = 0
    for item in ideal_session.measurement_stream():
        estimate = stream.push(item)
        if isinstance(item, CameraFrame):
            n_frames += 1
            returned.append(estimate)
        else:
            assert estimate is None
    return stream, returned, n_frames, stream.finish()


def test_push_returns_a_filtered_estimate_for_every_camera_frame(fixed_lag_run):
    _, returned, n_frames, _ = fixed_lag_run
    assert n_frames > 100
    assert len(returned) == n_frames
    assert all(e is not None and not e.smoothed for e in returned)
    assert all(e.latency_s > 0 and np.all(np.isfinite(e.q)) and e.v is not None for e in returned)


def test_smoothed_estimates_follow_after_the_lag(fixed_lag_run, ideal_session):
    stream, returned, _, traj = fixed_lag_run
    lag = stream.settings.smoothed_lag_s
    smoothed = stream.smoothed_
    assert smoothed and all(e.smoothed for e in smoothed)
    # One per node, in time order, each released once the stream was `lag` past it.
    assert np.all(np.diff([e.t for e in smoothed]) > 0)
    last_t = returned[-1].t
    assert smoothed[-1].t <= last_t - lag + 1e-9
    assert len(smoothed) == int(np.sum(traj.t <= last_t - lag + 1e-9))
    # pop_smoothed hands each one out exactly once.
    assert len(stream.pop_smoothed()) == len(smoothed)
    assert stream.pop_smoothed() == []


def test_online_estimate_converges_to_the_truth_on_an_ideal_session(fixed_lag_run, ideal_session):
    _, _, _, traj = fixed_lag_run
    smoothed = _errors(ideal_session, traj.t, traj.q)
    filtered = _errors(ideal_session, traj.t, traj.diagnostics["q_filtered"])
    assert smoothed["mean_angle_rmsd_deg"] < 0.5
    assert filtered["mean_angle_rmsd_deg"] < 0.8
    assert smoothed["mean_translation_rmsd_cm"] < 0.1
    # The smoothed estimate uses the frames after each node: at least as accurate.
    assert smoothed["mean_angle_rmsd_deg"] <= filtered["mean_angle_rmsd_deg"]


def test_isam2_matches_the_fixed_lag_smoother_and_smooths_the_whole_history(ideal_session, fixed_lag_run):
    _, _, _, fixed = fixed_lag_run
    traj = Isam2Smoother(SmootherConfig(**IDEAL_CONFIG)).estimate(ideal_session)
    assert traj.method == "isam2"
    np.testing.assert_allclose(traj.t, fixed.t)
    smoothed = _errors(ideal_session, traj.t, traj.q)
    filtered = _errors(ideal_session, traj.t, traj.diagnostics["q_filtered"])
    assert smoothed["mean_angle_rmsd_deg"] < 0.5
    assert smoothed["mean_angle_rmsd_deg"] <= filtered["mean_angle_rmsd_deg"]


def test_fixed_lag_window_stays_bounded(ideal_session):
    config = SmootherConfig(**IDEAL_CONFIG, lag_s=0.5)
    stream = FixedLagSmoother(config, OnlineSettings(smoothed_lag_s=0.25, marginalize_every_s=0.25)).online(
        ideal_session
    )
    sizes = []
    for item in ideal_session.measurement_stream():
        if stream.push(item) is not None:
            sizes.append(stream._backend.getLinearizationPoint().size())
    per_node = 2 + 3 * len(stream.units)  # q, v and per unit X, W, B
    # The window holds between lag_s and lag_s + one block of 60 Hz nodes.
    assert max(sizes) <= per_node * int(np.ceil((0.5 + 0.25) * 60 + 2))
    assert sizes[-1] < 0.5 * per_node * len(stream._nodes)


def test_a_unit_occluded_for_1_5_s_does_not_diverge():
    session = simulate_session("ideal", duration=4.0, seed=2)
    occluded = (session.markers.unit == "heel_r") & (session.markers.t > 1.5) & (session.markers.t < 3.0)
    session.markers = session.markers.select(~occluded)
    traj = FixedLagSmoother(SmootherConfig(**IDEAL_CONFIG)).estimate(session)
    q_true = np.stack([np.interp(traj.t, session.truth.t, session.truth.q[:, j]) for j in range(18)], axis=1)
    right_leg = slice(6, 12)

    def rms(q, mask):
        return float(np.sqrt(np.mean(np.rad2deg(q[mask] - q_true[mask])[:, right_leg] ** 2)))

    during = (traj.t > 1.5) & (traj.t < 3.0)
    # The heel's IMU, the kinematic link and the motion prior carry the right leg
    # through a whole swing without markers (dead reckoning at 100 Hz drifts by
    # centimetres, so degrees, not tenths); the smoother, seeing the unit again at
    # the end of the gap, does better than the filter.
    assert np.all(np.isfinite(traj.q))
    assert rms(traj.diagnostics["q_filtered"], during) < 10.0
    assert rms(traj.q, during) < 5.0
    assert rms(traj.q, during) < rms(traj.diagnostics["q_filtered"], during)
    # The markers pull the leg back once the unit is seen again.
    assert rms(traj.diagnostics["q_filtered"], traj.t > 3.5) < 1.5
    # Without its markers the leg is much worse when the IMU is ignored: the IMU is what holds it.
    no_imu = FixedLagSmoother(SmootherConfig(**IDEAL_CONFIG, use_imu=False)).estimate(session)
    assert rms(no_imu.diagnostics["q_filtered"], during) > 1.5 * rms(traj.diagnostics["q_filtered"], during)


# --------------------------------------------------------------------------- building blocks
def test_linearized_factor_equals_the_custom_factor_linearisation():
    model = LowerLimbModel()
    rng = np.random.default_rng(3)
    units = ("sacrum", "heel_r", "heel_l")
    q = model.inverse_geometry({u: model.unit_pose(np.zeros(18) + 0.1, u) for u in units})
    v = rng.normal(0.0, 0.5, 18)
    values = gtsam.Values()
    values.insert(keys.Q(0), q)
    values.insert(keys.V(0), v)
    poses, vels = [], []
    for u in units:
        pose = gtsam.Pose3(model.frame_pose(q, f"{u}_imu")).retract(rng.normal(0.0, 0.01, 6))
        vel = rng.normal(0.0, 0.3, 3)
        values.insert(keys.X(u, 0), pose)
        values.insert(keys.W(u, 0), vel)
        poses.append(pose)
        vels.append(vel)
    sigmas = kinematic.LinkSigmas()
    custom = kinematic.kinematic_link_factor(model, units, 0, sigmas)
    error, jac = kinematic.kinematic_link_error(model, units, q, v, poses, vels, True)
    terms = [(keys.Q(0), q, jac[0]), (keys.V(0), v, jac[1])]
    for i, u in enumerate(units):
        terms += [(keys.X(u, 0), poses[i], jac[2 + 2 * i]), (keys.W(u, 0), vels[i], jac[3 + 2 * i])]
    linear = linearized_factor(terms, error, np.tile(sigmas.vector(), 3))
    expected = custom.linearize(values)
    got = linear.linearize(values)
    A_expected, b_expected = expected.jacobian()
    A_got, b_got = got.jacobian()
    np.testing.assert_allclose(A_got, A_expected, atol=1e-9)
    np.testing.assert_allclose(b_got, b_expected, atol=1e-9)
    assert linear.error(values) == pytest.approx(custom.error(values), rel=1e-9)
    # Away from the linearisation point it is the first-order model of the custom factor.
    delta = gtsam.VectorValues()
    for key in custom.keys():
        delta.insert(key, rng.normal(0.0, 1e-4, values.zeroVectors().at(key).size))
    moved = values.retract(delta)
    assert linear.error(moved) == pytest.approx(custom.error(moved), rel=1e-3)


def test_streaming_preintegration_matches_the_batch_preintegration():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 0.5, 0.01) + rng.uniform(-0.001, 0.001, 50)
    acc = np.column_stack([np.sin(8 * t), 9.81 + np.cos(5 * t), 0.3 * t])
    gyro = np.column_stack([np.cos(6 * t), 0.2 * np.sin(3 * t), 0.1 + t])
    params = imu_factors.preintegration_params(imu_factors.ImuNoise())
    bias = gtsam.imuBias.ConstantBias()
    segments = imu_factors.ImuSegments(t, acc, gyro, max_gap=0.05)
    nodes = [0.05, 0.0667, 0.0833, 0.1, 0.2, 0.31]
    stream = StreamingPreintegrator(params, max_gap=0.05)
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
    params = imu_factors.preintegration_params(imu_factors.ImuNoise())
    stream = StreamingPreintegrator(params, max_gap=0.05)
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


def test_filtered_standard_deviation_is_reported_and_informed_by_the_data(ideal_session):
    stream = FixedLagSmoother(SmootherConfig(**IDEAL_CONFIG), OnlineSettings(filtered_std=True)).online(ideal_session)
    estimates = []
    for item in ideal_session.measurement_stream():
        if isinstance(item, CameraFrame) and item.t > 1.0:
            break
        estimate = stream.push(item)
        if estimate is not None:
            estimates.append(estimate)
    std = np.array([e.q_std for e in estimates])
    assert np.all(np.isfinite(std)) and np.all(std > 0)
    # Well below the first node's prior (10°, 5 cm): the markers and IMU inform every DoF.
    assert np.all(np.rad2deg(std[-1][[0, 1, 2, *range(6, 18)]]) < 5.0)
    assert np.all(std[-1][3:6] < 0.02)


def test_push_refuses_an_unknown_measurement(ideal_session):
    stream = FixedLagSmoother().online(ideal_session)
    with pytest.raises(TypeError, match="ImuSample or a CameraFrame"):
        stream.push(np.zeros(3))
    sample = ImuSample(t=0.0, unit="not_a_unit", acc=np.zeros(3), gyro=np.zeros(3))
    assert stream.push(sample) is None


# --------------------------------------------------------------------------- configuration
def test_registry_builds_the_online_estimators():
    isam2 = make_estimator("isam2")
    fixed = make_estimator("fixed-lag", overrides={"lag_s": 2.0})
    assert isinstance(isam2, Isam2Smoother) and not isinstance(isam2, FixedLagSmoother)
    assert isinstance(fixed, FixedLagSmoother) and fixed.config.lag_s == 2.0


def test_online_settings_are_validated():
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['lag'\]"):
        OnlineSettings.from_mapping({"lag": 1.0})
    with pytest.raises(ConfigError, match="smoothed_lag_s"):
        FixedLagSmoother(SmootherConfig(lag_s=0.5), OnlineSettings(smoothed_lag_s=1.0))
    with pytest.raises(ConfigError, match="bracelet_variables"):
        Isam2Smoother(SmootherConfig(bracelet_variables=True))
    with pytest.raises(ConfigError, match="motion prior"):
        Isam2Smoother(SmootherConfig(use_motion_prior=False, use_fourier=True))
    with pytest.raises(ConfigError, match="wildfire_threshold"):
        OnlineSettings(wildfire_threshold=-1.0)


# --------------------------------------------------------------------------- realistic sessions (slow)
@pytest.fixture(scope="module")
def paper_session():
    return simulate_session("paper2021", duration=8.0, seed=3)


@pytest.mark.slow
def test_smoothing_beats_filtering_on_a_noisy_session(paper_session):
    stream = FixedLagSmoother().online(paper_session)
    for item in paper_session.measurement_stream():
        stream.push(item)
    traj = stream.finish()
    filtered = _errors(paper_session, traj.t, traj.diagnostics["q_filtered"])
    smoothed = _errors(paper_session, traj.t, traj.q)
    released = stream.smoothed_
    at_lag = _errors(paper_session, np.array([e.t for e in released]), np.array([e.q for e in released]))
    assert smoothed["mean_angle_rmsd_deg"] < filtered["mean_angle_rmsd_deg"]
    assert at_lag["mean_angle_rmsd_deg"] < filtered["mean_angle_rmsd_deg"]
    assert smoothed["mean_translation_rmsd_cm"] < 1.5
    assert stream.counts_["imu_gaps"] == 0


@pytest.mark.slow
def test_a_unit_occluded_for_2_s_on_a_noisy_session_costs_a_bounded_error(paper_session):
    base = FixedLagSmoother().estimate(paper_session)
    occluded = copy.copy(paper_session)
    m = paper_session.markers
    occluded.markers = m.select(~((m.unit == "heel_l") & (m.t >= 3.0) & (m.t < 5.0)))
    traj = FixedLagSmoother().estimate(occluded)
    offset = float(paper_session.truth.sensors["imu_to_camera_offset"])
    keep = (paper_session.truth.t + offset >= 3.0) & (paper_session.truth.t + offset < 5.0)
    t_ref, q_ref = paper_session.truth.t[keep], paper_session.truth.q[keep]

    def mean_rmsd(tr):
        return joint_errors(tr.t - offset, tr.q, t_ref, q_ref)["mean_angle_rmsd_deg"]

    assert np.all(np.isfinite(traj.q))
    # Dead reckoning through a whole swing costs degrees, not tens of degrees (measured: 3.6°).
    assert mean_rmsd(traj) - mean_rmsd(base) < 5.0
    # Seen again, the leg comes back to the unoccluded estimate, closer the longer it is
    # seen (measured: mean angle RMS difference 0.80° after 5 s, 0.28° after 6 s; largest
    # sample 7.5°, 3.2°, then 1.9° after 6.5 s, the left knee near extension at heel strike).
    angles = [i for i in range(18) if i not in (3, 4, 5)]

    def difference(t0):
        after = base.t > t0
        return np.rad2deg(traj.q[after][:, angles] - base.q[after][:, angles])

    def mean_rms(d):
        return float(np.mean(np.sqrt(np.mean(d**2, axis=0))))

    assert mean_rms(difference(6.0)) < 0.5 * mean_rms(difference(5.0))
    assert mean_rms(difference(6.0)) < 0.5
    assert np.abs(difference(6.5)).max() < 3.0
