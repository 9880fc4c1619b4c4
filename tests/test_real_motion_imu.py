"""On real motion the simulated IMU is what the unit poses imply (gaitsam.sim.from_markers, issue 20).

The batch smoother loses to the per-frame fit on real-motion sessions; these tests pin the
simulator side of that question: the IMU streams made from a real trial's skin markers agree
with the finite differences of the noise-free unit poses (so the smoother's preintegration
is fed signals consistent with the camera poses), and the unit trajectories add no motion
between the trial's own samples.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.conventions import GRAVITY, UNIT_NAMES
from gaitsam.sim.anthropometry import CalibrationErrorConfig
from gaitsam.sim.config import load_preset
from gaitsam.sim.from_markers import MarkerDrivenSimulator

TRIAL = "c3d/motionanalysis_walk1.c3d"


@pytest.fixture(scope="module")
def real_session(shared_data: Path):
    import dataclasses

    config = dataclasses.replace(load_preset("paper2021"), calibration=CalibrationErrorConfig())
    simulator = MarkerDrivenSimulator(config, seed=1)
    return simulator, simulator.simulate(shared_data / TRIAL)


def _rate_and_acceleration(t: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body angular rate at the midpoints and world acceleration at the inner samples, by differences."""
    dt = np.diff(t)
    R = Rotation.from_matrix(T[:, :3, :3])
    w = (R[:-1].inv() * R[1:]).as_rotvec() / dt[:, None]
    p = T[:, :3, 3]
    a = 2 * ((p[2:] - p[1:-1]) / dt[1:, None] - (p[1:-1] - p[:-2]) / dt[:-1, None]) / (dt[1:, None] + dt[:-1, None])
    return w, a


def test_the_noise_free_imu_is_the_derivative_of_the_unit_poses(real_session) -> None:
    """Gyro and specific force against the differences of the noise-free IMU poses at 100 Hz.

    The differences carry a truncation error of order dt² times the third derivative: on
    this trial's swinging heels (up to 8 rad/s, 40 m/s²) about 0.005 rad/s and 0.02 m/s² RMS,
    one to two orders below the signals and the preset's noise floor.
    """
    _, session = real_session
    sensors = session.truth.sensors
    for unit in UNIT_NAMES:
        t = np.asarray(session.imu[unit].t, dtype=float)
        T = np.asarray(sensors[f"{unit}__w_T_imu"])
        gyro, acc = np.asarray(sensors[f"{unit}__gyro"]), np.asarray(sensors[f"{unit}__acc"])
        w_fd, a_fd = _rate_and_acceleration(t, T)
        f_fd = np.einsum("nji,nj->ni", T[1:-1, :3, :3], a_fd - GRAVITY)
        gyro_rms = np.sqrt(np.mean((0.5 * (gyro[:-1] + gyro[1:]) - w_fd) ** 2))
        acc_rms = np.sqrt(np.mean((acc[1:-1] - f_fd) ** 2))
        assert gyro_rms < 0.01, (unit, gyro_rms)
        assert acc_rms < 0.05, (unit, acc_rms)
        # and the signals are real motion, not a trajectory at rest
        assert np.sqrt(np.mean(gyro**2)) > 0.3
        assert np.sqrt(np.mean((acc - acc.mean(axis=0)) ** 2)) > 1.0


def test_the_unit_trajectories_follow_the_trials_own_samples(real_session) -> None:
    """The spline through the trial's unit poses meets them and adds no motion between them.

    At the trial's frames the spline's rate and acceleration equal the differences of the
    sampled poses to within their truncation error (the trial is low-passed at 6 Hz).
    """
    simulator, _ = real_session
    t = np.asarray(simulator.trial_.t, dtype=float)
    for unit, trajectory in simulator.trajectories_.items():
        T, _, a, w, _ = trajectory.kinematics(t)
        w_fd, a_fd = _rate_and_acceleration(t, T)
        assert np.sqrt(np.mean((0.5 * (w[:-1] + w[1:]) - w_fd) ** 2)) < 0.02, unit
        assert np.sqrt(np.mean((a[1:-1] - a_fd) ** 2)) < 0.1, unit
