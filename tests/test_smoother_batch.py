"""Batch factor-graph smoother: configs, noiseless recovery, covariance, windows, vs EKF-FS."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from gaitsam.conventions import LEFT_LEG_INDICES, ROTATION_INDICES
from gaitsam.estimators.base import ConfigError, load_config
from gaitsam.estimators.config import SmootherConfig
from gaitsam.estimators.registry import make_estimator
from gaitsam.estimators.smoother import BatchSmoother
from gaitsam.session import MarkerObservations

sim = pytest.importorskip("gaitsam.sim.simulate", reason="the simulator is needed for behavioural tests")

# The ideal preset has exact marker poses and IMU signals, so the noise models are
# set to match: tight markers and kinematic link.  What remains is the zero-order
# hold of the IMU and the priors, made weak (the motion prior too).
IDEAL = {
    "marker.rotation_sigma_deg": 0.05,
    "marker.position_sigma_m": 1e-4,
    "marker.depth_factor": 1.0,
    "link.rotation_sigma_deg": 0.05,
    "link.position_sigma_m": 1e-4,
    "link.velocity_sigma_mps": 0.002,
    "motion.angular_density": 50.0,
    "motion.translation_density": 2.0,
}


def config(**overrides) -> SmootherConfig:
    """The ideal-session config with ``section__field`` overrides (``batch__workers=1``)."""
    return load_config(SmootherConfig, None, {**IDEAL, **{k.replace("__", "."): v for k, v in overrides.items()}})


def truth_at(session, t: np.ndarray) -> np.ndarray:
    """True q at camera-clock times ``t`` (cubic spline of the 100 Hz truth)."""
    offset = session.imu_to_camera_offset or 0.0
    return CubicSpline(session.truth.t + offset, session.truth.q, axis=0)(t)


def angle_rmsd_deg(traj, session, skip_s: float = 0.0) -> np.ndarray:
    keep = traj.t >= traj.t[0] + skip_s
    err = traj.q[keep] - truth_at(session, traj.t[keep])
    return np.rad2deg(np.sqrt(np.mean(err[:, ROTATION_INDICES] ** 2, axis=0)))


@pytest.fixture(scope="module")
def ideal_session():
    return sim.simulate_session("ideal", duration=3.0, seed=4)


@pytest.fixture(scope="module")
def ideal_trajectory(ideal_session):
    return BatchSmoother(config()).estimate(ideal_session)


def test_config_refuses_bad_values(tmp_path):
    with pytest.raises(ConfigError, match=r"marker\.kernel"):
        load_config(SmootherConfig, None, {"marker.kernel": "tukey"})
    with pytest.raises(ConfigError, match=r"link\.position_sigma_m"):
        load_config(SmootherConfig, None, {"link.position_sigma_m": -1.0})
    with pytest.raises(ConfigError, match=r"motion\.enabled or fourier\.enabled"):
        load_config(SmootherConfig, None, {"motion.enabled": False})
    bad = tmp_path / "bad.toml"
    bad.write_text("[marker]\nsigma = 3.0\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*marker\.sigma"):
        load_config(SmootherConfig, bad)
    flat = tmp_path / "flat.toml"
    flat.write_text("marker_position_sigma_m = 0.003\n")
    with pytest.raises(ConfigError, match=r"unknown field.*marker_position_sigma_m"):
        load_config(SmootherConfig, flat)


def test_named_presets_mirror_the_paper_models():
    ca = make_estimator("fg-ca")
    fs = make_estimator("fg-fs")
    assert isinstance(ca, BatchSmoother) and isinstance(fs, BatchSmoother)
    assert ca.config.motion.enabled and not ca.config.fourier.enabled
    assert fs.config.fourier.enabled and not fs.config.motion.enabled
    assert fs.config.fourier.harmonics == 4  # the paper's N_H
    assert make_estimator("batch").name == "batch"
    fast = make_estimator("batch-fast").config
    assert not fast.camera.refine and not fast.batch.compute_covariance


def test_the_shipped_batch_config_lists_the_defaults():
    """``configs/batch.toml`` is the complete, commented reference: it must say what the code does."""
    from importlib import resources

    with resources.as_file(resources.files("gaitsam") / "configs" / "batch.toml") as path:
        assert load_config(SmootherConfig, path) == SmootherConfig()
    for method in ("batch", "batch-fast", "fg-ca", "fg-fs", "isam2", "fixed-lag"):
        assert (resources.files("gaitsam") / "configs" / f"{method}.toml").is_file(), method


def test_noiseless_session_is_recovered(ideal_session, ideal_trajectory):
    rmsd = angle_rmsd_deg(ideal_trajectory, ideal_session)
    assert rmsd.mean() < 0.1
    assert rmsd.max() < 0.25
    offset = ideal_session.imu_to_camera_offset or 0.0
    err_t = ideal_trajectory.q[:, :6] - truth_at(ideal_session, ideal_trajectory.t)[:, :6]
    assert np.sqrt(np.mean(err_t[:, 3:] ** 2)) < 1e-3  # pelvis translations under 1 mm
    assert ideal_trajectory.diagnostics["converged"]
    assert offset == 0.0


def test_marginal_covariances_are_proper(ideal_trajectory):
    cov = ideal_trajectory.q_cov
    assert cov.shape == (len(ideal_trajectory), 18, 18)
    assert np.allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov[len(cov) // 2]) > 0)
    std = ideal_trajectory.q_std()
    assert np.all(std > 0) and np.all(np.rad2deg(std[:, ROTATION_INDICES]) < 1.0)


def without_unit(markers: MarkerObservations, unit: str, t0: float, t1: float) -> MarkerObservations:
    keep = ~((markers.unit == unit) & (markers.t >= t0) & (markers.t < t1))
    return markers.select(keep)


def test_occlusion_raises_the_uncertainty_of_that_leg(ideal_session):
    """A heel unit unseen for 0.8 s: its leg's marginal std grows there, and IMU
    preintegration bridges the gap far better than the marker-only initial guess,
    which can only hold the leg still.  (The bound reflects 100 Hz sampling of a
    swinging heel: dead reckoning drifts by about a centimetre over the gap.)"""
    import copy

    session = copy.copy(ideal_session)
    session.markers = without_unit(ideal_session.markers, "heel_l", 1.0, 1.8)
    smoother = BatchSmoother(config())
    traj = smoother.estimate(session)
    std = traj.q_std()
    inside = (traj.t > 1.3) & (traj.t < 1.5)
    outside = (traj.t > 2.3) & (traj.t < 2.7)
    assert np.all(std[inside][:, LEFT_LEG_INDICES].mean(0) > 2.0 * std[outside][:, LEFT_LEG_INDICES].mean(0))
    gap = (traj.t > 1.0) & (traj.t < 1.8)
    truth = truth_at(session, traj.t[gap])
    err = np.rad2deg(np.abs(traj.q[gap] - truth))[:, LEFT_LEG_INDICES]
    # The marker-only guess: per-node inverse geometry (behind a filter start, its fallback).
    initial = smoother.problem_.initial
    q_init, _ = getattr(initial, "fallback", initial).trajectory(traj.t, 0, len(traj))
    err_init = np.rad2deg(np.abs(q_init[gap] - truth))[:, LEFT_LEG_INDICES]
    assert err.max() < 10.0
    assert err.mean() < 0.25 * err_init.mean()


def test_overlapping_windows_agree_with_one_window(ideal_session, ideal_trajectory):
    windowed = BatchSmoother(config(batch__window_s=1.6, batch__window_overlap_s=0.5)).estimate(ideal_session)
    assert windowed.diagnostics["windows"] > 1
    assert np.array_equal(windowed.t, ideal_trajectory.t)
    diff = np.rad2deg(np.abs(windowed.q - ideal_trajectory.q))[:, ROTATION_INDICES]
    assert np.sqrt(np.mean(diff**2)) < 0.1
    assert np.all(np.isfinite(windowed.q_cov))


def test_batch_beats_ekf_fs_on_a_short_paper2021_session():
    ekf_fs = pytest.importorskip("gaitsam.estimators.ekf_fs", reason="EKF-FS is not installed")
    session = sim.simulate_session("paper2021", duration=4.0, seed=3)
    batch = BatchSmoother().estimate(session)
    ekf = ekf_fs.EkfFs(ekf_fs.EkfFsConfig()).estimate(session)
    batch_rmsd = angle_rmsd_deg(batch, session, skip_s=0.5).mean()
    keep = (ekf.t >= batch.t[0]) & (ekf.t <= batch.t[-1])
    ekf_err = ekf.q[keep] - truth_at(session, ekf.t[keep])
    ekf_rmsd = np.rad2deg(np.sqrt(np.mean(ekf_err[:, ROTATION_INDICES] ** 2, axis=0))).mean()
    assert batch_rmsd < ekf_rmsd


def test_marginal_covariances_match_gtsam_marginals(ideal_session):
    """The top-down Bayes-tree recovery gives GTSAM's own marginals (to rounding)."""
    import gtsam
    from gaitsam.factors import adapter, keys

    from gaitsam.estimators.lm import levenberg_marquardt
    from gaitsam.estimators.marginals import q_marginal_covariances
    from gaitsam.estimators.problem import offline_problem
    from gaitsam.estimators.smoother import build_window

    problem, data = offline_problem(ideal_session, config())
    k0, k1 = 10, 70
    q0, v0 = problem.initial.trajectory(data.nodes.t[k0:k1], k0, k1)
    window = build_window(problem, k0, k1, q0, v0)
    _, linear, _ = levenberg_marquardt(
        window.graph, window.values, batches=adapter.batch(window.residuals), max_iterations=3
    )
    ours = q_marginal_covariances(linear, k0, k1)
    marginals = gtsam.Marginals(linear, gtsam.VectorValues())
    reference = np.stack([marginals.marginalCovariance(keys.Q(k)) for k in range(k0, k1)])
    assert ours.shape == (k1 - k0, 18, 18)
    assert np.allclose(ours, reference, rtol=1e-8, atol=1e-12 * np.abs(reference).max())


def test_workers_setting_is_validated_and_resolved(monkeypatch):
    from gaitsam.estimators.windows import WORKERS_ENV, available_cpus, resolve_workers

    with pytest.raises(ConfigError, match=r"batch\.workers"):
        config(batch__workers=-1)
    with pytest.raises(ConfigError, match=r"batch\.workers"):
        config(batch__workers=1.5)
    monkeypatch.delenv(WORKERS_ENV, raising=False)
    assert resolve_workers(0) == available_cpus()
    assert resolve_workers(3) == 3
    monkeypatch.setenv(WORKERS_ENV, "1")
    assert resolve_workers(0) == 1
    assert resolve_workers(2) == 2  # an explicit setting wins over the environment
    monkeypatch.setenv(WORKERS_ENV, "zero")
    with pytest.raises(ConfigError, match=WORKERS_ENV):
        resolve_workers(0)


def test_window_layout_covers_the_trial_once():
    from gaitsam.estimators.windows import window_layout

    t = np.arange(3600) / 60.0

    def layout(workers, minimum=20.0, tt=t):
        return window_layout(tt, 70.0, 4.0, workers, minimum)

    assert layout(1) == [(0, 3600, 0, 3600)]
    for workers in (2, 3):
        spans = layout(workers)
        assert len(spans) == workers
        kept = np.concatenate([np.arange(keep0, keep1) for _, _, keep0, keep1 in spans])
        assert np.array_equal(kept, np.arange(3600))  # every node kept by exactly one window
        for k0, k1, keep0, keep1 in spans:
            assert k0 <= keep0 < keep1 <= k1
            assert t[k1 - 1] - t[k0] <= 60.0 / workers + 4.0 + 1e-9
    # Windows never shorter than min_parallel_window_s: 60 s allows two of 32 s, not five.
    assert len(layout(5, 30.0)) == 2
    # A trial shorter than two minimal windows stays whole.
    assert len(layout(2, tt=t[:1800])) == 1


def test_parallel_windows_give_the_serial_answer(ideal_session):
    """Independent windows: solving them in worker processes changes nothing but the clock."""
    options = dict(batch__window_s=1.6, batch__window_overlap_s=0.5, batch__min_parallel_window_s=1.2)
    serial = BatchSmoother(config(**options, batch__workers=1)).estimate(ideal_session)
    parallel_smoother = BatchSmoother(config(**options, batch__workers=2))
    parallel = parallel_smoother.estimate(ideal_session)
    assert serial.diagnostics["windows"] == parallel.diagnostics["windows"] == 3
    assert serial.diagnostics["workers"] == 1
    if parallel.diagnostics["workers"] > 1:  # fork is available (Linux, main thread)
        assert len({w["pid"] for w in parallel_smoother.windows_}) > 1
    assert np.allclose(parallel.q, serial.q, rtol=0, atol=1e-9)
    assert np.allclose(parallel.v, serial.v, rtol=0, atol=1e-8)
    assert np.allclose(parallel.q_cov, serial.q_cov, rtol=1e-6, atol=1e-15)
    assert parallel.diagnostics["flips_resolved"] == serial.diagnostics["flips_resolved"]
    assert parallel.diagnostics["cpu_time_s"] > 0


def _die_in_worker(span):
    """A worker killed mid-solve (e.g. by the OOM killer); module level, so that it pickles."""
    import os

    os._exit(1)


def test_dead_workers_fall_back_to_the_serial_solve(ideal_session, monkeypatch):
    import gaitsam.estimators.windows as windows

    options = dict(batch__window_s=1.6, batch__window_overlap_s=0.5, batch__min_parallel_window_s=1.2)
    if not windows.can_fork():
        pytest.skip("worker processes cannot be forked here")
    serial = BatchSmoother(config(**options, batch__workers=1)).estimate(ideal_session)
    monkeypatch.setattr(windows, "_solve_forked", _die_in_worker)
    with pytest.warns(UserWarning, match="serially"):
        fallback = BatchSmoother(config(**options, batch__workers=2)).estimate(ideal_session)
    assert fallback.diagnostics["workers"] == 1
    assert np.allclose(fallback.q, serial.q, rtol=0, atol=1e-12)


def test_each_camera_frame_gets_a_node_at_its_own_time():
    # Capture 0: cam1 4 ms after cam0 (paper2021's offset) -> two nodes; capture 1: 1 ms
    # apart -> one node at the mean time; capture 2 unseen -> an interpolated node.
    from gaitsam.estimators.nodes import NodeConfig, node_table

    t = [0.0, 0.0, 0.004, 0.0167, 0.0177, 0.050]
    markers = MarkerObservations(
        t=t,
        frame=[0, 0, 0, 1, 1, 3],
        camera=["cam0", "cam0", "cam1", "cam0", "cam1", "cam0"],
        unit=["sacrum"] * 6,
        role=["central", "left", "central", "central", "central", "central"],
        marker_id=[0, 1, 0, 0, 0, 0],
        position=np.zeros((6, 3)),
        quaternion=np.tile([1.0, 0.0, 0.0, 0.0], (6, 1)),
    )
    nodes = node_table(markers, NodeConfig(merge_tolerance_s=0.002))
    np.testing.assert_allclose(nodes.t, [0.0, 0.004, 0.0172, 0.5 * (0.0172 + 0.050), 0.050])
    np.testing.assert_array_equal(nodes.frame, [0, 0, 1, 2, 3])
    assert [sorted(r.tolist()) for r in nodes.rows] == [[0, 1], [2], [3, 4], [], [5]]
    # A tolerance wider than the camera offset puts both cameras of a capture on one node.
    wide = node_table(markers, NodeConfig(merge_tolerance_s=0.005))
    np.testing.assert_allclose(wide.t, [0.002, 0.0172, 0.5 * (0.0172 + 0.050), 0.050])
    assert [sorted(r.tolist()) for r in wide.rows] == [[0, 1, 2], [3, 4], [], [5]]
    with pytest.raises(ConfigError, match=r"nodes\.merge_tolerance_s"):
        NodeConfig(merge_tolerance_s=0.0005)


def test_observations_are_moved_to_their_node_time():
    # Noiseless markers from two cameras 4 ms apart, both on one node per capture: each
    # observation is moved to its node's time with the unit's twist, and then agrees with
    # the true pose there, where before it was a camera offset away.
    import copy

    from gaitsam.factors import keys

    from gaitsam.estimators.problem import offline_problem
    from gaitsam.sim.config import load_preset

    cfg = copy.deepcopy(load_preset("ideal"))
    cfg.cameras[1].start_time = 0.004
    session = sim.Simulator(cfg, seed=4).simulate(2.0)
    problem, data = offline_problem(session, config(nodes__merge_tolerance_s=0.010))
    offset = session.imu_to_camera_offset or 0.0
    spline = CubicSpline(session.truth.t + offset, session.truth.q, axis=0)
    table = data.rows
    rows = np.concatenate(data.nodes.rows)
    node_of_row = np.repeat(np.arange(len(data.nodes)), [r.size for r in data.nodes.rows])
    truth, velocity = [], []
    for r, k in zip(rows, node_of_row):
        t_k = data.nodes.t[k]
        values = problem.node_values(k, spline(t_k), spline(t_k, 1))
        u = str(session.markers.unit[r])
        truth.append(values[keys.X(u, k)].matrix())
        velocity.append(values[keys.W(u, k)])
    truth, velocity = np.stack(truth), np.stack(velocity)
    dt = data.nodes.t[node_of_row] - table.t[rows]
    observed = table.imu[rows]
    shifted = table.at_node_time(rows, dt, observed, velocity, table.gyro[rows])

    def errors(T):
        dR = np.einsum("nji,njk->nik", T[:, :3, :3], truth[:, :3, :3])
        angle = np.rad2deg(np.arccos(np.clip(0.5 * (np.trace(dR, axis1=1, axis2=2) - 1.0), -1.0, 1.0)))
        return angle, np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1)

    moving = np.abs(dt) > 1e-3
    assert moving.sum() > 100  # the cameras' frames are 2 ms either side of their node
    angle_before, position_before = errors(observed)
    angle_after, position_after = errors(shifted)
    fast = moving & (angle_before > 0.2)  # a heel in swing: tenths of a degree in 2 ms
    assert fast.sum() > 10
    assert np.median(angle_after[fast]) < 0.1 * np.median(angle_before[fast])
    assert np.median(position_after[moving]) < 0.2 * np.median(position_before[moving])


def test_mean_angle_prior_pull_per_second_does_not_depend_on_the_node_rate():
    from gaitsam.factors.priors import mean_angle_sigmas

    rel = [1.0, 1.0, 1.0, 10.0, 1.0, 10.0]
    at_60 = mean_angle_sigmas(0.2, rel, 60.0)
    at_120 = mean_angle_sigmas(0.2, rel, 120.0)
    assert np.all(np.isinf(at_60[:6]))
    np.testing.assert_allclose(at_60[6:12], 0.2 * np.sqrt(rel))
    # Information per second, rate / σ², is the same at both rates.
    np.testing.assert_allclose(120.0 / at_120[6:] ** 2, 60.0 / at_60[6:] ** 2)
    with pytest.raises(ValueError, match="6 values"):
        mean_angle_sigmas(0.2, [1.0, 1.0], 60.0)
    with pytest.raises(ValueError, match="positive"):
        mean_angle_sigmas(0.2, rel, 0.0)


# --------------------------------------------------------------------------- nodes without cameras
def test_a_camera_outage_still_has_nodes_that_the_imu_bridges(ideal_session):
    """No camera frame at all for 0.6 s: nodes every 1/60 s through it, the IMU carries the legs."""
    import copy

    session = copy.copy(ideal_session)
    m = ideal_session.markers
    session.markers = m.select(~((m.t >= 1.2) & (m.t < 1.8)))
    traj = BatchSmoother(config()).estimate(session)
    gap = (traj.t > 1.2) & (traj.t < 1.8)
    assert gap.sum() >= 30
    assert np.max(np.diff(traj.t)) < 0.02
    truth = truth_at(session, traj.t[gap])
    err = np.rad2deg(np.abs(traj.q[gap] - truth))[:, ROTATION_INDICES]
    assert np.all(np.isfinite(err)) and err.mean() < 2.0


def test_a_session_without_marker_observations_constructs_and_solves(ideal_session):
    """IMU, kinematic chain and priors alone: nodes on the IMU's clock and a finite answer.
    (Without any pose observation the heading and position drift: only the solve is checked.)"""
    import copy

    session = copy.copy(ideal_session)
    session.markers = MarkerObservations.empty()
    session.cameras = {}
    traj = BatchSmoother(config(camera__refine=False)).estimate(session)
    imu_t = session.imu["sacrum"].t
    assert traj.t[0] == pytest.approx(imu_t[0], abs=0.02) and traj.t[-1] == pytest.approx(imu_t[-1], abs=0.02)
    assert np.all(np.isfinite(traj.q))
    assert traj.diagnostics["converged"]


def test_a_regular_grid_of_nodes(ideal_session, ideal_trajectory):
    traj = BatchSmoother(config(nodes__grid_hz=50.0)).estimate(ideal_session)
    np.testing.assert_allclose(np.diff(traj.t), 0.02, atol=1e-9)
    assert angle_rmsd_deg(traj, ideal_session).mean() < 0.2


# --------------------------------------------------------------------------- every family offline
def test_fourier_periodicity_as_factors_of_the_batch():
    """fg-fs: phase and coefficients are variables solved in turn with the trajectory."""
    session = sim.simulate_session("paper2021", duration=6.0, seed=3)
    fs = make_estimator("fg-fs", overrides={"batch.compute_covariance": False, "camera.refine": False})
    traj = fs.estimate(session)
    rmsd = angle_rmsd_deg(traj, session, skip_s=0.5).mean()
    assert rmsd < 6.0
    assert traj.diagnostics["converged"]
    assert sum(w["series_iterations"] for w in fs.windows_) > 0


def test_bracelet_and_camera_variables_offline(ideal_session, ideal_trajectory):
    """On calibrated data the variables stay at their priors and the estimate does not move."""
    traj = BatchSmoother(
        config(bracelet__variables=True, camera__variables=True, batch__compute_covariance=False)
    ).estimate(ideal_session)
    diff = np.rad2deg(np.abs(traj.q - ideal_trajectory.q))[:, ROTATION_INDICES]
    assert np.sqrt(np.mean(diff**2)) < 0.2


def test_marker_rows_prepared_per_block_are_the_rows_of_the_whole_trial(ideal_session, monkeypatch):
    """Marker rows are prepared a block of nodes at a time (memory bounded by the window):
    every node sees the same prepared observations as from the whole trial's table."""
    from gaitsam.estimators.problem import OfflineData

    monkeypatch.setattr(OfflineData, "ROWS_BLOCK_NODES", 7)
    monkeypatch.setattr(OfflineData, "KEPT_BLOCKS", 1)
    data = OfflineData(ideal_session, config())
    whole = data.rows
    for k in range(len(data.nodes)):
        for table, rows, dt in data.observations_at(k):
            every = data.nodes.rows[k]
            np.testing.assert_array_equal(table.t[rows], whole.t[every])
            np.testing.assert_array_equal(dt, data.nodes.t[k] - whole.t[every])
            for name in (
                "usable",
                "unit",
                "pose",
                "alt",
                "cov",
                "cov_alt",
                "info",
                "imu",
                "imu_alt",
                "cov_imu",
                "gyro",
            ):
                np.testing.assert_array_equal(getattr(table, name)[rows], getattr(whole, name)[every], err_msg=name)


@pytest.mark.slow
def test_marker_rows_prepared_per_block_give_the_same_estimate(ideal_session, monkeypatch):
    """Blocks of a few nodes, evicted as soon as no window holds them, change no estimate."""
    from gaitsam.estimators.problem import OfflineData

    options = dict(batch__workers=1, batch__max_iterations=4)
    monkeypatch.setattr(OfflineData, "ROWS_BLOCK_NODES", 10**9)
    whole = BatchSmoother(config(**options)).estimate(ideal_session)
    monkeypatch.setattr(OfflineData, "ROWS_BLOCK_NODES", 7)
    monkeypatch.setattr(OfflineData, "KEPT_BLOCKS", 1)
    blocks = BatchSmoother(config(**options)).estimate(ideal_session)
    np.testing.assert_array_equal(blocks.q, whole.q)
    np.testing.assert_array_equal(blocks.q_cov, whole.q_cov)
