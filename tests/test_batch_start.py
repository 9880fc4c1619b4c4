"""Where the batch smoother starts (``[batch] start``): inverse geometry or a filter's trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.estimators import initial
from gaitsam.estimators.base import ConfigError, load_config
from gaitsam.estimators.config import SmootherConfig
from gaitsam.estimators.initial import FilterStart
from gaitsam.estimators.problem import offline_problem
from gaitsam.estimators.smoother import BatchSmoother

sim = pytest.importorskip("gaitsam.sim.simulate", reason="the simulator is needed for behavioural tests")


@pytest.fixture(scope="module")
def ideal_session():
    return sim.simulate_session("ideal", duration=3.0, seed=4)


def _rmsd_deg(traj, session) -> float:
    from gaitsam.gait.metrics import joint_errors

    offset = session.imu_to_camera_offset or 0.0
    return joint_errors(traj.t - offset, traj.q, session.truth.t, session.truth.q, skip_s=0.5)["mean_angle_rmsd_deg"]


def test_config_refuses_an_unknown_start():
    with pytest.raises(ConfigError, match=r"batch\.start.*inverse-geometry"):
        load_config(SmootherConfig, None, {"batch.start": "kalman"})


@pytest.fixture(scope="module")
def both_starts(ideal_session):
    # The 3 s session is shorter than a filter start needs (MIN_FILTER_SPAN_S): lifted here, to test the
    # mechanism itself on a session that is quick to solve.
    data = ideal_session.input()
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(initial, "MIN_FILTER_SPAN_S", 0.0)
        for start in ("inverse-geometry", "ekf-ca"):
            cfg = load_config(SmootherConfig, None, {"batch.start": start, "batch.workers": 1})
            out[start] = BatchSmoother(cfg).estimate(data)
    return out


def test_a_short_trial_starts_from_inverse_geometry(ideal_session):
    traj = BatchSmoother(load_config(SmootherConfig, None, {"batch.workers": 1})).estimate(ideal_session.input())
    assert traj.diagnostics["start"] == "inverse-geometry"
    assert "shorter than a ekf-ca start needs" in traj.diagnostics["start_note"]


def test_a_filter_start_converges_as_well_as_inverse_geometry_on_noiseless_data(ideal_session, both_starts):
    """Noise-free data: both starts end near the truth, at nearly the same cost.

    Not at the same optimum: near knee extension the problem has more than one, and on
    this session the EKF-CA start settles one swing (1.0–1.2 s) in another, 11° of knee
    away, at a cost 0.2 % higher (0.71° against 0.62°).
    """
    ig, ekf = both_starts["inverse-geometry"], both_starts["ekf-ca"]
    assert ekf.diagnostics["start"] == "ekf-ca" and ekf.diagnostics["start_cpu_s"] > 0
    assert ig.diagnostics["start"] == "inverse-geometry" and "start_cpu_s" not in ig.diagnostics
    assert "start_fallback" not in ekf.diagnostics
    np.testing.assert_array_equal(ig.t, ekf.t)
    assert abs(ekf.diagnostics["final_error"] / ig.diagnostics["final_error"] - 1.0) < 0.005
    assert _rmsd_deg(ig, ideal_session) < 0.8 and _rmsd_deg(ekf, ideal_session) < 0.8


def test_a_filter_that_lost_track_hands_its_window_to_inverse_geometry(ideal_session):
    data = ideal_session.input()
    problem, od = offline_problem(data, load_config(SmootherConfig, None, {}))
    t = od.nodes.t
    q_ig, v_ig = problem.initial.trajectory(t, 0, len(t))
    lost = q_ig.copy()
    lost[:, 3] += 1.0  # the pelvis a metre forward of where the cameras see it
    start = FilterStart(t, lost, v_ig, problem.initial)
    q, v = start.trajectory(t, 0, len(t))
    np.testing.assert_allclose(q, q_ig)
    np.testing.assert_allclose(v, v_ig)
    ((k0, k1, why),) = start.fallback_windows
    assert (k0, k1) == (0, len(t)) and "from the observed ones" in why
    # A trajectory that ends before the window does not start it either.
    short = FilterStart(t[: len(t) // 3], q_ig[: len(t) // 3], v_ig[: len(t) // 3], problem.initial)
    short.trajectory(t, 0, len(t))
    assert "does not cover" in short.fallback_windows[0][2]
    # A plausible one is used as it is once past its first 2 s (its transient), where inverse
    # geometry starts the nodes, blended into the filter over 0.25 s.
    good = FilterStart(t, q_ig + 0.01, v_ig, problem.initial, warm_up_s=2.0)
    q, _ = good.trajectory(t, 0, len(t))
    settled = t >= t[0] + 2.0
    np.testing.assert_allclose(q[settled], q_ig[settled] + 0.01)
    np.testing.assert_allclose(q[t < t[0] + 1.75], q_ig[t < t[0] + 1.75])
    blend = ~settled & (t >= t[0] + 1.75)
    offset = q[blend] - q_ig[blend]
    assert np.all((offset >= -1e-12) & (offset <= 0.01 + 1e-12)) and np.any((offset > 1e-4) & (offset < 0.0099))
    assert not good.fallback_windows


def test_a_filter_start_without_camera_frames_leaves_inverse_geometry(ideal_session):
    """The filters need a camera frame to start: an IMU-only session starts as before, and says so."""
    import copy

    from gaitsam.session import MarkerObservations

    session = copy.copy(ideal_session)
    session.markers = MarkerObservations.empty()
    session.cameras = {}
    cfg = load_config(SmootherConfig, None, {"batch.start": "ekf-ca", "camera.refine": False, "batch.workers": 1})
    traj = BatchSmoother(cfg).estimate(session)
    assert traj.diagnostics["start"] == "inverse-geometry"
    assert "gave no trajectory" in traj.diagnostics["start_note"]
    assert np.all(np.isfinite(traj.q))


def test_a_doubtful_filter_start_is_solved_from_both_starts_and_the_lower_cost_kept(ideal_session, both_starts):
    """A filter start with one knee 20° off: its unit poses are off at the 90th percentile, not the median.

    Such a window is solved from the filter's trajectory and from inverse geometry, and
    the lower final cost is kept (on the hard preset, seed 4, one window of three
    stalled from the EKF-CA start at 1.6 times the cost).
    """
    from gaitsam.conventions import COORDINATE_INDEX
    from gaitsam.estimators import smoother

    data = ideal_session.input()
    cfg = load_config(SmootherConfig, None, {"batch.start": "ekf-ca", "batch.workers": 1})
    problem, od = offline_problem(data, cfg)
    t = od.nodes.t
    q_ig, v_ig = problem.initial.trajectory(t, 0, len(t))
    off = q_ig.copy()
    off[:, COORDINATE_INDEX["knee_angle_r"]] += np.deg2rad(20.0)

    start = FilterStart(t, off, v_ig, problem.initial, warm_up_s=0.0, name="ekf-ca")
    names = [name for name, _, _ in start.starts(t, 0, len(t))]
    assert names == ["ekf-ca", "inverse-geometry"] and not start.fallback_windows
    ((_, _, why),) = start.doubtful_windows
    assert "90th percentile" in why
    good = FilterStart(t, q_ig, v_ig, problem.initial, warm_up_s=0.0, name="ekf-ca")
    assert [name for name, _, _ in good.starts(t, 0, len(t))] == ["ekf-ca"]

    def doubtful_filter_start(session, name, fallback, doubtful_rotation_deg):
        return FilterStart(
            t, off, v_ig, fallback, warm_up_s=0.0, doubtful_rotation_deg=doubtful_rotation_deg, name=name
        ), {"start": name}

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(smoother, "filter_start", doubtful_filter_start)
        estimator = BatchSmoother(cfg)
        traj = estimator.estimate(data)
    (window,) = estimator.windows_
    assert set(window["start_tried"]) == {"ekf-ca", "inverse-geometry"}
    assert window["final_error"] == min(window["start_tried"].values())
    assert window["start_tried"][window["start_chosen"]] == window["final_error"]
    (chosen,) = traj.diagnostics["start_chosen"]
    assert f"kept {window['start_chosen']}" in chosen
    # From inverse geometry the same window reaches the cost of the plain inverse-geometry start.
    ig_cost = both_starts["inverse-geometry"].diagnostics["final_error"]
    assert window["start_tried"]["inverse-geometry"] == pytest.approx(ig_cost, rel=1e-9)
    assert _rmsd_deg(traj, ideal_session) < 0.8
    # A filter start that is not in doubt is solved once.
    assert "start_chosen" not in both_starts["ekf-ca"].diagnostics
