"""The ``ideal`` preset is self-consistent: truth FK gives the marker poses, Eq. 1 gives
the IMU signals, and integrating those signals gives back the unit trajectories."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from gaitsam.conventions import GRAVITY, MARKER_ROLES, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.session import Session
from gaitsam.sim import Simulator, load_preset, simulate_session


@pytest.fixture(scope="module")
def ideal():
    sim = Simulator(load_preset("ideal"), seed=3)
    session = sim.simulate(3.0)
    return sim, session


def test_calibrated_subject_is_the_truth(ideal):
    _, s = ideal
    assert s.subject.to_dict()["skeleton"] == s.truth.subject.to_dict()["skeleton"]
    assert s.subject.to_dict()["units"] == s.truth.subject.to_dict()["units"]


def test_marker_poses_are_truth_fk_at_frame_times(ideal):
    sim, s = ideal
    model = LowerLimbModel(s.truth.subject)
    obs = s.markers
    assert len(obs) > 0
    # Every row: FK of the true motion at the frame time (no offset, no jitter in ideal).
    rows = np.arange(0, len(obs), 7)
    Q, _, _ = sim.gait_.evaluate(obs.t[rows])
    poses = obs.poses()
    for q, k in zip(Q, rows):
        expected = model.marker_pose(q, str(obs.unit[k]), str(obs.role[k]))
        np.testing.assert_allclose(poses[k], expected, atol=1e-12)
    # Rows at the IMU times use the session's own truth.q directly.
    index = {round(t * 1e6): i for i, t in enumerate(s.truth.t)}
    common = [
        k
        for k in range(len(obs))
        if round(obs.t[k] * 1e6) in index and abs(obs.t[k] * 100 - round(obs.t[k] * 100)) < 1e-9
    ]
    assert len(common) > 100
    for k in common[::5]:
        q = s.truth.q[index[round(obs.t[k] * 1e6)]]
        np.testing.assert_allclose(poses[k], model.marker_pose(q, str(obs.unit[k]), str(obs.role[k])), atol=1e-12)


def test_every_marker_seen_when_facing_the_cameras(ideal):
    _, s = ideal
    n_frames = {cam: np.unique(s.markers.for_camera(cam).frame).size for cam in s.markers.camera_names()}
    assert len(n_frames) == 2
    # The sacrum always faces the cameras behind the treadmill: seen in every frame.
    for cam in n_frames:
        sacrum = s.markers.for_camera(cam).for_unit("sacrum")
        for role in MARKER_ROLES:
            assert np.sum(sacrum.role == role) == 3.0 * 60


def test_ideal_imu_is_equation_1(ideal):
    _, s = ideal
    model = LowerLimbModel(s.truth.subject)
    v, a = s.truth.sensors["v"], s.truth.sensors["a"]
    for unit in UNIT_NAMES:
        for k in range(0, len(s.truth.t), 23):
            gyro, acc = model.imu_measurements(s.truth.q[k], v[k], a[k], unit)
            np.testing.assert_allclose(s.imu[unit].gyro[k], gyro, atol=1e-10)
            np.testing.assert_allclose(s.imu[unit].acc[k], acc, atol=1e-10)


def test_true_velocities_are_derivatives_of_q(ideal):
    sim, _ = ideal
    t = np.linspace(0.5, 2.5, 50)
    h = 1e-5
    q_plus, v_plus, _ = sim.gait_.evaluate(t + h)
    q_minus, v_minus, _ = sim.gait_.evaluate(t - h)
    _, v, a = sim.gait_.evaluate(t)
    np.testing.assert_allclose((q_plus - q_minus) / (2 * h), v, atol=1e-6)
    np.testing.assert_allclose((v_plus - v_minus) / (2 * h), a, atol=1e-4)


def _integration_errors(session: Session, unit: str, window: int) -> tuple[float, float]:
    """Largest position and rotation error of GTSAM preintegration of the session's IMU
    samples over ``window`` samples, started from the true NavState."""
    T = session.truth.sensors[f"{unit}__w_T_imu"]
    vel = session.truth.sensors[f"{unit}__w_v_imu"]
    stream = session.imu[unit]
    params = gtsam.PreintegrationParams(GRAVITY.copy())
    for setter in (params.setAccelerometerCovariance, params.setGyroscopeCovariance, params.setIntegrationCovariance):
        setter(np.eye(3) * 1e-8)
    dt = float(stream.t[1] - stream.t[0])
    bias = gtsam.imuBias.ConstantBias()
    worst_p = worst_r = 0.0
    for k0 in range(0, len(stream) - window - 1, window):
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        for k in range(k0, k0 + window):
            # Midpoint of consecutive samples: second-order accurate.
            pim.integrateMeasurement(
                0.5 * (stream.acc[k] + stream.acc[k + 1]), 0.5 * (stream.gyro[k] + stream.gyro[k + 1]), dt
            )
        predicted = pim.predict(gtsam.NavState(gtsam.Pose3(T[k0]), vel[k0]), bias)
        end = T[k0 + window]
        worst_p = max(worst_p, float(np.linalg.norm(predicted.position() - end[:3, 3])))
        rot = gtsam.Rot3(end[:3, :3]).between(predicted.attitude())
        worst_r = max(worst_r, float(np.linalg.norm(gtsam.Rot3.Logmap(rot))))
    return worst_p, worst_r


def test_integrating_true_imu_reproduces_unit_trajectories():
    """0.1 s windows of GTSAM preintegration (a first-order scheme): the error shrinks
    about tenfold from 100 Hz to 1 kHz, so it is discretisation only, not a modelling
    inconsistency (which would not shrink with the rate)."""
    base = load_preset("ideal")
    errors = {}
    for rate in (100.0, 1000.0):
        config = dataclasses.replace(base, imu=dataclasses.replace(base.imu, rate_hz=rate))
        session = simulate_session(config, duration=1.5, seed=2)
        errors[rate] = [_integration_errors(session, unit, int(0.1 * rate)) for unit in UNIT_NAMES]
    for (p100, r100), (p1000, r1000) in zip(errors[100.0], errors[1000.0]):
        assert p100 < 6e-3 and r100 < np.deg2rad(0.3)
        assert p1000 < 8e-4 and r1000 < np.deg2rad(0.03)
        assert p1000 < p100 / 7.0


def test_same_seed_same_session(tmp_path):
    a = simulate_session("paper2021", duration=2.0, seed=5)
    b = simulate_session("paper2021", duration=2.0, seed=5)
    c = simulate_session("paper2021", duration=2.0, seed=6)
    for unit in UNIT_NAMES:
        np.testing.assert_array_equal(a.imu[unit].acc, b.imu[unit].acc)
        np.testing.assert_array_equal(a.imu[unit].gyro, b.imu[unit].gyro)
        assert not np.allclose(a.imu[unit].gyro, c.imu[unit].gyro)
    np.testing.assert_array_equal(a.markers.position, b.markers.position)
    np.testing.assert_array_equal(a.markers.t, b.markers.t)
    np.testing.assert_array_equal(a.truth.q, b.truth.q)
    assert a.subject.to_dict() == b.subject.to_dict()
    # And written to disk, byte for byte (apart from the creation time).
    a.metadata["created"] = b.metadata["created"] = "2026-01-01T00:00:00+00:00"
    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    for f in ("markers.csv", "imu_heel_r.csv", "subject.toml", "session.toml", "truth/coordinates.mot"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_simulated_session_round_trips_through_files(tmp_path, ideal):
    _, s = ideal
    s.save(tmp_path / "ideal")
    back = Session.load(tmp_path / "ideal")
    np.testing.assert_allclose(back.truth.q, s.truth.q, atol=1e-9)
    np.testing.assert_array_equal(back.markers.position, s.markers.position)
    np.testing.assert_array_equal(back.imu["sacrum"].acc, s.imu["sacrum"].acc)
    np.testing.assert_array_equal(back.truth.sensors["heel_r__w_T_unit"], s.truth.sensors["heel_r__w_T_unit"])
    assert back.belt_speed == pytest.approx(s.belt_speed)
