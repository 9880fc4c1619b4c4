"""Online factor-graph smoothers (isam2, fixed-lag) against the simulator's truth.

Behaviour, not speed: latency is measured by ``scripts/bench_online.py``.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools

import numpy as np
import pytest

from gaitsam.estimators.base import ConfigError, load_config
from gaitsam.estimators.config import SmootherConfig
from gaitsam.estimators.incremental import FixedLagSmoother, Isam2Smoother
from gaitsam.estimators.registry import make_estimator
from gaitsam.gait.metrics import joint_errors
from gaitsam.session import CameraFrame, ImuSample
from gaitsam.sim import simulate_session

# The ideal preset has no soft-tissue artefact: a tight kinematic link is the right
# model there.  A livelier motion prior suits filtering (the newest node is predicted
# from the motion model alone).  On noiseless data the c1 prior only biases: it is kept
# at its former weight (15° per node at 60 nodes/s, the ideal cameras sharing nodes).
IDEAL_CONFIG = {
    "mean_angle.sigma_deg": 15.0,
    # The paper's R_θ: with the smoothers' default (hip flexion's variance doubled) the fixed-lag
    # smoother ends 0.16° from the batch on this 3 s ideal session (0.28° against 0.44°, the batch
    # converged), beyond the 0.1° that test_online_estimate_equals_the_batch_estimate_on_an_ideal_session
    # asks; with the paper's R_θ they agree.
    "mean_angle.relative_variances": [1.0, 1.0, 1.0, 10.0, 1.0, 10.0],
    "motion.angular_density": 50.0,
    "motion.translation_density": 2.0,
    "link.rotation_sigma_deg": 0.5,
    "link.position_sigma_m": 0.001,
}


def config(**overrides) -> SmootherConfig:
    """The ideal-session config with ``section__field`` overrides (``online__lag_s=0.5``)."""
    return load_config(
        SmootherConfig, None, {**IDEAL_CONFIG, **{k.replace("__", "."): v for k, v in overrides.items()}}
    )


@pytest.fixture(scope="module")
def ideal_session():
    return simulate_session("ideal", duration=3.0, seed=1)


def _errors(session, t, q):
    offset = float(session.truth.sensors.get("imu_to_camera_offset", 0.0))
    return joint_errors(t - offset, q, session.truth.t, session.truth.q, skip_s=1.0)


@pytest.fixture(scope="module")
def fixed_lag_run(ideal_session):
    estimator = FixedLagSmoother(config())
    stream = estimator.online(ideal_session)
    pushed = []  # (measurement, what its push returned)
    for item in ideal_session.measurement_stream():
        pushed.append((item, stream.push(item)))
    returned = [e for _, e in pushed if e is not None]
    n_frames = sum(isinstance(item, CameraFrame) for item, _ in pushed)
    return stream, returned, n_frames, stream.finish(), pushed


def test_push_returns_one_filtered_estimate_per_capture(fixed_lag_run, ideal_session):
    _, returned, n_frames, traj, pushed = fixed_lag_run
    n_cameras = len(ideal_session.cameras)
    assert n_cameras == 2 and n_frames > 100
    # Every capture's frames go into one update: one estimate per node, in time order.
    assert len(returned) == len(traj.t)
    np.testing.assert_array_equal([e.t for e in returned], traj.t)
    assert all(not e.smoothed and e.latency_s > 0 and np.all(np.isfinite(e.q)) and e.v is not None for e in returned)
    # The push that completes a capture returns its estimate, stamped at its first frame:
    # a frame's push returns None only while its capture waits for the other camera.
    tolerance = config().nodes.merge_tolerance_s
    frames = [(item, estimate) for item, estimate in pushed if isinstance(item, CameraFrame)]
    for (item, estimate), (following, _) in itertools.pairwise(frames):
        if estimate is None:
            assert following.camera != item.camera and following.t - item.t <= tolerance
        else:
            assert estimate.t <= item.t and item.t - estimate.t <= tolerance


def test_a_silent_camera_delays_its_capture_by_one_measurement_only(ideal_session, fixed_lag_run):
    """With one camera dropped for half a second, each of its captures is completed by the
    next measurement stamped past the merge tolerance: no node is lost or stalled."""
    _, _, _, full, _ = fixed_lag_run
    silent = ("cam1", 1.0, 1.5)
    cameras = {item.camera for item in ideal_session.measurement_stream() if isinstance(item, CameraFrame)}
    assert silent[0] in cameras
    stream = FixedLagSmoother(config()).online(ideal_session)
    tolerance = config().nodes.merge_tolerance_s
    returned = []
    for item in ideal_session.measurement_stream():
        if isinstance(item, CameraFrame) and item.camera == silent[0] and silent[1] <= item.t < silent[2]:
            continue
        estimate = stream.push(item)
        if estimate is not None:
            returned.append((item.t, estimate, isinstance(item, ImuSample)))
    traj = stream.finish()
    assert len(returned) == len(traj.t) == len(full.t)
    # Inside the gap the estimate waits for a later measurement, never longer than the
    # tolerance plus one IMU period.
    inside = [(t, e, by_imu) for t, e, by_imu in returned if silent[1] + 0.05 <= e.t < silent[2] - 0.05]
    assert inside
    assert all(tolerance < t - e.t <= tolerance + 0.011 for t, e, _ in inside)
    # An IMU sample completes a capture as well as the next frame does.
    assert any(by_imu for _, _, by_imu in inside)
    assert not any(by_imu for t, e, by_imu in returned if e.t < silent[1] - 0.05)
    rmsd = _errors(ideal_session, traj.t, traj.q)["mean_angle_rmsd_deg"]
    assert rmsd < _errors(ideal_session, full.t, full.q)["mean_angle_rmsd_deg"] + 0.1


def test_skipped_frames_open_no_imu_only_nodes(ideal_session):
    """Frames a live loop drops to catch up (``skip``) are not an outage: no IMU-only node is
    opened over them (each would cost a full update), and the estimate resumes after them."""
    gap = (1.0, 1.5)

    def run(skip: bool):
        stream = FixedLagSmoother(config()).online(ideal_session)
        for item in ideal_session.measurement_stream():
            if isinstance(item, CameraFrame) and gap[0] <= item.t < gap[1]:
                if skip:
                    stream.skip(item)
                continue
            stream.push(item)
        return stream.finish()

    dropped, skipped = run(False), run(True)
    inside = (skipped.t > gap[0] + 0.02) & (skipped.t < gap[1] - 0.02)
    assert not inside.any()
    # Dropped without a word, the same frames are an outage: IMU-only nodes fill it.
    assert np.count_nonzero((dropped.t > gap[0] + 0.02) & (dropped.t < gap[1] - 0.02)) > 20
    # The first node after the skipped frames starts from its own frame's unit poses (the
    # motion model predicts nothing over half a second): as accurate as through the outage.
    offset = float(ideal_session.truth.sensors.get("imu_to_camera_offset", 0.0))

    def after_gap(traj):
        keep = traj.t >= gap[1]
        e = joint_errors(traj.t[keep] - offset, traj.q[keep], ideal_session.truth.t, ideal_session.truth.q, skip_s=0.0)
        return e["mean_angle_rmsd_deg"]

    assert np.all(np.isfinite(skipped.q))
    assert after_gap(skipped) < 1.0
    assert after_gap(skipped) < after_gap(dropped) + 0.2


def test_smoothed_estimates_follow_after_the_lag(fixed_lag_run, ideal_session):
    stream, returned, _, traj, _ = fixed_lag_run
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


def test_online_estimate_equals_the_batch_estimate_on_an_ideal_session(fixed_lag_run, ideal_session):
    """The same problem online and offline: the fixed-lag smoother, relinearising its
    Python residuals as their nodes move, ends where the batch solve of the whole trial does."""
    from gaitsam.estimators.smoother import BatchSmoother

    _, _, _, traj, _ = fixed_lag_run
    batch = BatchSmoother(config(batch__compute_covariance=False)).estimate(ideal_session)
    smoothed = _errors(ideal_session, traj.t, traj.q)
    filtered = _errors(ideal_session, traj.t, traj.diagnostics["q_filtered"])
    offline = _errors(ideal_session, batch.t, batch.q)
    assert abs(smoothed["mean_angle_rmsd_deg"] - offline["mean_angle_rmsd_deg"]) < 0.1
    assert smoothed["mean_angle_rmsd_deg"] < 0.7
    assert filtered["mean_angle_rmsd_deg"] < 0.8
    assert smoothed["mean_translation_rmsd_cm"] < 0.1
    # The smoothed estimate uses the frames after each node: at least as accurate.
    assert smoothed["mean_angle_rmsd_deg"] <= filtered["mean_angle_rmsd_deg"]
    assert traj.diagnostics["relinearized_nodes"] > 0


def test_isam2_matches_the_fixed_lag_smoother_and_smooths_the_whole_history(ideal_session, fixed_lag_run):
    _, _, _, fixed, _ = fixed_lag_run
    traj = Isam2Smoother(config()).estimate(ideal_session)
    assert traj.method == "isam2"
    np.testing.assert_allclose(traj.t, fixed.t)
    smoothed = _errors(ideal_session, traj.t, traj.q)
    filtered = _errors(ideal_session, traj.t, traj.diagnostics["q_filtered"])
    assert smoothed["mean_angle_rmsd_deg"] < 0.7
    assert smoothed["mean_angle_rmsd_deg"] <= filtered["mean_angle_rmsd_deg"]
    fixed_rmsd = _errors(ideal_session, fixed.t, fixed.q)["mean_angle_rmsd_deg"]
    assert smoothed["mean_angle_rmsd_deg"] <= fixed_rmsd + 0.05


def test_fixed_lag_window_stays_bounded(ideal_session):
    cfg = config(online__lag_s=0.5, online__smoothed_lag_s=0.25, online__marginalize_every_s=0.25)
    stream = FixedLagSmoother(cfg).online(ideal_session)
    sizes = []
    for item in ideal_session.measurement_stream():
        if stream.push(item) is not None:
            sizes.append(stream._backend.getLinearizationPoint().size())
    per_node = 2 + 2 * len(stream.units) + 1  # q, v, per unit X, W, and (at most) a bias block each
    # The window holds between lag_s and lag_s + one block of 60 Hz nodes.
    assert max(sizes) <= per_node * int(np.ceil((0.5 + 0.25) * 60 + 2))
    assert sizes[-1] < 0.5 * per_node * len(stream._nodes)
    # What the stream itself keeps is bounded too: a node that left the window holds no
    # marker rows (about 40 kB a node) and no NavStates, only its time and estimate.
    left = sorted(stream._final)
    assert len(left) > 0.5 * len(stream._nodes)
    assert all(stream.data.observations[j] == [] and not stream._nodes[j].poses for j in left)
    assert any(stream.data.observations[j] for j in range(left[-1] + 1, len(stream._nodes)))
    assert len(stream.finish().t) == len(stream._nodes)


def test_isam2_keeps_the_rows_of_recent_nodes_only_and_estimates_as_if_it_kept_them_all(ideal_session, monkeypatch):
    """Full history, bounded stream memory: a node past its last relinearisation check keeps
    no marker rows, NavStates or tracked residuals (they are never read again), and the
    trajectory is the one of a stream that keeps everything, to the bit."""
    stream = Isam2Smoother(config()).online(ideal_session)
    for item in ideal_session.measurement_stream():
        stream.push(item)
    n = len(stream._nodes)
    settled = [j for j in range(n) if not stream.data.observations[j]]
    assert len(settled) > 0.8 * n
    assert all(not stream._nodes[j].poses and j not in stream._python._tracked for j in settled)
    # The newest nodes keep theirs: their residuals may still be linearised again.
    assert stream.data.observations[n - 1] and (n - 1) in stream._python._tracked
    traj = stream.finish()
    monkeypatch.setattr(type(stream), "_settle", lambda self: None)
    kept_all = Isam2Smoother(config()).estimate(ideal_session)
    np.testing.assert_array_equal(traj.q, kept_all.q)
    np.testing.assert_array_equal(traj.diagnostics["q_filtered"], kept_all.diagnostics["q_filtered"])


def test_a_unit_occluded_for_1_5_s_does_not_diverge():
    session = simulate_session("ideal", duration=4.0, seed=2)
    occluded = (session.markers.unit == "heel_r") & (session.markers.t > 1.5) & (session.markers.t < 3.0)
    session.markers = session.markers.select(~occluded)
    traj = FixedLagSmoother(config()).estimate(session)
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
    no_imu = FixedLagSmoother(config(imu__enabled=False)).estimate(session)
    assert rms(no_imu.diagnostics["q_filtered"], during) > 1.5 * rms(traj.diagnostics["q_filtered"], during)


def test_filtered_standard_deviation_is_reported_and_informed_by_the_data(ideal_session):
    stream = FixedLagSmoother(config(online__filtered_std=True)).online(ideal_session)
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
    fixed = make_estimator("fixed-lag", overrides={"online.lag_s": 2.0})
    assert isinstance(isam2, Isam2Smoother) and not isinstance(isam2, FixedLagSmoother)
    assert isinstance(fixed, FixedLagSmoother) and fixed.config.online.lag_s == 2.0


def test_online_settings_are_validated(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown field online\.lag \(did you mean online\.lag_s\?\)"):
        load_config(SmootherConfig, None, {"online.lag": 1.0})
    with pytest.raises(ConfigError, match="smoothed_lag_s"):
        FixedLagSmoother(config(online__lag_s=0.5, online__smoothed_lag_s=1.0))
    with pytest.raises(ConfigError, match="wildfire_threshold"):
        config(online__wildfire_threshold=-1.0)
    with pytest.raises(ConfigError, match="python_factors"):
        config(online__python_factors="frozen")
    with pytest.raises(ConfigError, match="grid_hz is offline only"):
        Isam2Smoother(config(nodes__grid_hz=30.0))
    path = tmp_path / "typo.toml"
    path.write_text("[online]\nsmoothed_lagg_s = 0.3\n")
    with pytest.raises(ConfigError, match="smoothed_lagg_s"):
        make_estimator("isam2", config=path)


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


# --------------------------------------------------------------------------- every family online
def test_fourier_bracelet_and_camera_variables_online(ideal_session):
    """fg-fs online (phase and coefficients as variables of the window) with the bracelet
    and camera transforms as variables: every family reaches the fixed-lag smoother."""
    from gaitsam.factors import keys

    cfg = config(motion__enabled=False, fourier__enabled=True, bracelet__variables=True, camera__variables=True)
    stream = FixedLagSmoother(cfg).online(ideal_session)
    for item in ideal_session.measurement_stream():
        stream.push(item)
    names = {family.name for family in stream.problem.families}
    assert {"fourier", "bracelet", "camera"} <= names and "motion" not in names
    window = stream._backend.getLinearizationPoint()
    letters = {chr(gtsam_symbol(key)) for key in window.keys()}
    assert {"p", "c", "m", "e"} <= letters
    # The frequency is estimated: near the simulated stride frequency, not the 0.9 Hz start.
    k = len(stream._nodes) - 1
    omega = stream._backend.calculateEstimateVector(keys.P(k))[1]
    stride_hz = 1.0 / np.mean(np.diff(ideal_session.truth.sensors["right_heel_strikes"]))
    assert abs(omega / (2 * np.pi) - stride_hz) < 0.1 * stride_hz
    traj = stream.finish()
    assert np.all(np.isfinite(traj.q))
    assert _errors(ideal_session, traj.t, traj.q)["mean_angle_rmsd_deg"] < 1.5


def gtsam_symbol(key: int) -> int:
    import gtsam

    return gtsam.Symbol(key).chr()


def test_a_camera_outage_gets_nodes_from_the_imu_clock(ideal_session):
    m = ideal_session.markers
    session = copy.copy(ideal_session)
    session.markers = m.select(~((m.t >= 1.2) & (m.t < 1.8)))
    traj = FixedLagSmoother(config()).estimate(session)
    assert np.max(np.diff(traj.t)) < 1.5 / 60.0 + 1e-6
    gap = (traj.t > 1.2) & (traj.t < 1.8)
    assert gap.sum() >= 30 and np.all(np.isfinite(traj.q))


def test_a_stream_without_cameras_starts_on_the_imu_and_runs(ideal_session):
    from gaitsam.session import MarkerObservations

    session = copy.copy(ideal_session)
    session.markers = MarkerObservations.empty()
    session.cameras = {}
    traj = FixedLagSmoother(config()).estimate(session)
    assert len(traj) > 100 and np.all(np.isfinite(traj.q))
    assert traj.t[0] == pytest.approx(session.imu["sacrum"].t[0], abs=0.02)


@pytest.mark.parametrize("offset", [0.03, -0.03])
def test_a_clock_offset_only_relabels_the_imu_times(ideal_session, offset):
    """The same data with the IMU stamped ``offset`` earlier on its own clock (and the offset
    known) is the same problem: node times stay increasing through a camera outage, and the
    estimate is the zero-offset one.  Streams merge on their own clocks, so with a positive
    offset each IMU sample arrives ahead of the frames of its camera time; an outage node
    opened on the sample's camera time landed before a held capture (a negative interval)."""
    m = ideal_session.markers
    base = copy.copy(ideal_session)
    base.markers = m.select(~((m.t >= 1.2) & (m.t < 1.8)))
    shifted = copy.copy(base)
    shifted.imu = {u: dataclasses.replace(s, t=s.t - offset) for u, s in base.imu.items()}
    shifted.imu_to_camera_offset = float(base.imu_to_camera_offset or 0.0) + offset
    ref = FixedLagSmoother(config()).estimate(base)
    traj = FixedLagSmoother(config()).estimate(shifted)
    assert np.all(np.diff(traj.t) > 0)
    assert len(traj) == len(ref)
    np.testing.assert_allclose(traj.t, ref.t, atol=1e-9)
    assert traj.diagnostics["imu_gaps"] == ref.diagnostics["imu_gaps"] == 0
    e_ref = _errors(base, ref.t, ref.q)["mean_angle_rmsd_deg"]
    e = _errors(base, traj.t, traj.q)["mean_angle_rmsd_deg"]
    assert e == pytest.approx(e_ref, abs=0.05)


def test_a_capture_older_than_the_newest_node_is_counted_late_and_not_estimated(ideal_session):
    stream = FixedLagSmoother(config()).online(ideal_session)
    items = list(ideal_session.measurement_stream())
    first_frame = next(item for item in items if isinstance(item, CameraFrame))
    cut = next(i for i, item in enumerate(items) if item.t > 0.5)
    for item in items[:cut]:
        stream.push(item)
    n_filtered = len(stream.filtered_)
    assert stream.push(first_frame) is None
    for item in items[cut : cut + 100]:  # a later IMU sample flushes it, if it were held
        stream.push(item)
    traj = stream.finish()
    assert traj.diagnostics["late_captures"] == 1
    assert np.all(np.diff(traj.t) > 0) and len(stream.filtered_) > n_filtered


def test_the_motion_prior_refuses_a_non_positive_interval():
    from gaitsam.factors.priors import motion_prior_sqrt_information

    with pytest.raises(ValueError, match="positive interval"):
        motion_prior_sqrt_information(-0.01, np.ones(18))
