"""Cameras optional: sessions without markers.csv, camera outages, the treadmill pelvis prior.

Accuracy through outages and without cameras is measured by ``scripts/bench_outage.py``;
these tests check the behaviour: such sessions load and run, the estimate stays finite,
and the batch's covariance grows where the cameras are gone.
"""

from __future__ import annotations

import copy

import gtsam
import numpy as np
import pytest
from gaitsam.factors import keys
from gaitsam.factors.stance import StanceConfig, StanceFamily

from gaitsam.estimators.registry import make_estimator
from gaitsam.session import ImuStream, MarkerObservations, Session, SessionError
from gaitsam.sim import simulate_session


@pytest.fixture(scope="module")
def ideal_session():
    return simulate_session("ideal", duration=3.0, seed=2)


def _without_marker_file(session, folder, *, unname: bool):
    session.save(folder)
    (folder / "markers.csv").unlink()
    if unname:
        toml = folder / "session.toml"
        toml.write_text("".join(line for line in toml.read_text().splitlines(True) if not line.startswith("markers =")))


def test_a_session_folder_without_markers_csv_loads_as_imu_only(ideal_session, tmp_path):
    _without_marker_file(ideal_session, tmp_path / "s", unname=True)
    loaded = Session.load(tmp_path / "s")
    assert len(loaded.markers) == 0
    assert set(loaded.imu) == set(ideal_session.imu)
    assert len(loaded.imu["sacrum"]) == len(ideal_session.imu["sacrum"])


def test_a_marker_file_named_in_session_toml_must_exist(ideal_session, tmp_path):
    _without_marker_file(ideal_session, tmp_path / "s", unname=False)
    with pytest.raises(SessionError, match=r"markers\.csv: file not found"):
        Session.load(tmp_path / "s")


def test_the_fixed_lag_smoother_runs_a_recorded_session_without_marker_rows(ideal_session):
    # The cameras are declared (their poses are in session.toml) but sent nothing: the
    # stream must start on the IMU instead of waiting for a frame that never comes.
    session = copy.copy(ideal_session)
    session.markers = MarkerObservations.empty()
    assert session.cameras
    traj = make_estimator("fixed-lag").estimate(session.input())
    assert len(traj) > 100 and np.all(np.isfinite(traj.q))
    assert traj.t[0] == pytest.approx(session.imu["sacrum"].t[0] + (session.imu_to_camera_offset or 0.0), abs=0.02)


def test_overground_without_cameras_the_fixed_lag_smoother_still_solves():
    # Overground nothing but the start's priors holds the pelvis: Cholesky fails on that
    # system ("indeterminant linear system"), so the stream must solve it by QR.  On a
    # treadmill the stance family holds the pelvis and Cholesky is safe (the test above).
    # Cholesky fails on the first update, so half a second tells the two apart.
    session = simulate_session("ideal", duration=0.5, seed=2)
    session.markers = MarkerObservations.empty()
    session.belt_speed = None
    traj = make_estimator("fixed-lag").estimate(session.input())
    assert len(traj) > 20 and np.all(np.isfinite(traj.q))


def test_on_a_treadmill_the_pelvis_is_held_over_the_belt_and_overground_it_is_not():
    times = np.arange(5) / 60.0
    swinging = (np.full((6, 3), 3.0), np.full((6, 3), 3.0))  # no heel in stance
    units = ["sacrum", "heel_r", "heel_l"]

    def family(belt_speed):
        return StanceFamily(
            StanceConfig(enabled=True), units, times, lambda u, t0, t1: swinging, belt_speed, pelvis_units=units
        )

    treadmill = family(1.1)
    (factor,) = treadmill.node(2, None).factors
    assert list(factor.keys()) == [keys.W("sacrum", 2)]
    values = gtsam.Values()
    values.insert(keys.W("sacrum", 2), np.array([0.15, 0.0, 0.0]))  # one σ forward
    assert factor.error(values) == pytest.approx(0.5, rel=1e-9)
    assert treadmill.pelvis_nodes == 1 and treadmill.stance_nodes == 0
    assert family(None).node(2, None).factors == []
    assert family(0.0).node(2, None).factors == []


def test_without_cameras_the_treadmill_prior_gives_the_batch_a_finite_wider_covariance():
    session = simulate_session("paper2021", duration=4.0, seed=3)
    stance = {"stance.enabled": True}
    with_cameras = make_estimator("batch", overrides=stance).estimate(session.input()).q_std()
    imu_only = copy.copy(session)
    imu_only.markers = MarkerObservations.empty()
    traj = make_estimator("batch", overrides=stance).estimate(imu_only.input())
    std = traj.q_std()
    # The IMUs alone observe no absolute velocity: the pelvis prior on the treadmill is
    # what makes the information matrix regular (without it the marginals are singular).
    assert std is not None and np.all(np.isfinite(std))
    assert np.median(std[:, 3:6]) > 5.0 * np.median(with_cameras[:, 3:6])
    assert np.median(std[:, 6:]) > np.median(with_cameras[:, 6:])
    # Standing start: the pelvis is at its height over the belt, not on the floor.
    t_ref = session.truth.times_on_camera_clock()
    height = np.interp(t_ref, traj.t, traj.q[:, 4])
    assert np.max(np.abs(height - session.truth.q[:, 4])) < 0.1


def test_the_checks_before_estimation_accept_a_trial_without_cameras_with_a_warning(ideal_session, tmp_path):
    from gaitsam.checks import check_inputs

    _without_marker_file(ideal_session, tmp_path / "s", unname=True)
    report = check_inputs(Session.load(tmp_path / "s"))
    assert report.problems == []
    assert any("no camera frame; estimated from the IMUs alone" in w for w in report.warnings)
    short = copy.copy(ideal_session)
    short.markers = MarkerObservations.empty()
    keep = {u: s.t < s.t[0] + 0.5 for u, s in short.imu.items()}
    short.imu = {u: ImuStream(s.t[keep[u]], s.acc[keep[u]], s.gyro[keep[u]]) for u, s in short.imu.items()}
    assert any("IMU streams last under" in p for p in check_inputs(short).problems)
