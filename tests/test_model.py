"""LowerLimbModel against finite differences, geometry and known postures."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from gaitsam.conventions import COORDINATE_INDEX, GRAVITY, N_DOF, THETA_M, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject

EPS = 1e-6


@pytest.fixture(scope="module")
def model() -> LowerLimbModel:
    return LowerLimbModel(Subject())


def random_state(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = THETA_M + rng.normal(0.0, 0.35, N_DOF)
    q[3:6] = [0.2, 0.93, -0.05] + rng.normal(0.0, 0.05, 3)
    return q, rng.normal(0.0, 1.5, N_DOF), rng.normal(0.0, 5.0, N_DOF)


def central_difference(f, x: np.ndarray) -> np.ndarray:
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = EPS
        cols.append((f(x + d) - f(x - d)) / (2 * EPS))
    return np.array(cols).T


def assert_close_relative(analytic: np.ndarray, numeric: np.ndarray, rtol: float = 1e-6) -> None:
    scale = max(1.0, np.abs(numeric).max())
    assert np.abs(analytic - numeric).max() <= rtol * scale, np.abs(analytic - numeric).max()


def test_dimensions_and_frames(model):
    assert model.model.nq == N_DOF and model.model.nv == N_DOF
    for unit in UNIT_NAMES:
        for name in (unit, f"{unit}_imu", f"{unit}_left", f"{unit}_right"):
            assert name in model.frame_names
    for seg in ("pelvis", "femur_r", "tibia_r", "foot_r", "femur_l", "tibia_l", "foot_l"):
        assert seg in model.frame_names


def test_standing_posture_geometry(model):
    """At q = 0 (pelvis at 0.95 m) the legs hang straight below the hip centres."""
    s = model.subject
    q = np.zeros(N_DOF)
    q[COORDINATE_INDEX["pelvis_ty"]] = 0.95
    for side in ("r", "l"):
        hip = model.point_position(q, f"hip_centre_{side}")
        knee = model.point_position(q, f"knee_centre_{side}")
        ankle = model.point_position(q, f"ankle_centre_{side}")
        np.testing.assert_allclose(hip, [0, 0.95, 0] + s.hip_centre(side), atol=1e-12)
        np.testing.assert_allclose(hip - knee, [0, s.femur_length(side), 0], atol=1e-12)
        np.testing.assert_allclose(knee - ankle, [0, s.tibia_length(side), 0], atol=1e-12)


def test_sign_conventions(model):
    """Gait2392 signs: hip flexion brings the knee forward, knee flexion (negative)
    brings the ankle backwards, dorsiflexion lifts the toe, +adduction moves the knee medially."""
    q = np.zeros(N_DOF)
    q[COORDINATE_INDEX["pelvis_ty"]] = 0.95
    for side, medial in (("r", -1.0), ("l", 1.0)):
        flexed = q.copy()
        flexed[COORDINATE_INDEX[f"hip_flexion_{side}"]] = 0.3
        forward = (
            model.point_position(flexed, f"knee_centre_{side}")[0] - model.point_position(q, f"knee_centre_{side}")[0]
        )
        assert forward > 0.1
        knee_flexed = q.copy()
        knee_flexed[COORDINATE_INDEX[f"knee_angle_{side}"]] = -0.5
        assert model.point_position(knee_flexed, f"ankle_centre_{side}")[0] < -0.05
        dorsi = q.copy()
        dorsi[COORDINATE_INDEX[f"ankle_angle_{side}"]] = 0.3
        assert model.point_position(dorsi, f"toe_{side}")[1] > model.point_position(q, f"toe_{side}")[1] + 0.02
        add = q.copy()
        add[COORDINATE_INDEX[f"hip_adduction_{side}"]] = 0.2
        shift = model.point_position(add, f"knee_centre_{side}")[2] - model.point_position(q, f"knee_centre_{side}")[2]
        assert medial * shift > 0.05


@pytest.mark.parametrize("seed", range(4))
def test_pose_jacobian_matches_finite_differences(model, seed):
    import gtsam

    q, _, _ = random_state(seed)
    for frame in ("sacrum", "heel_r_left", "heel_l_imu", "foot_r", "tibia_l"):
        T, J = model.frame_pose_jacobian(q, frame)
        P = gtsam.Pose3(T)
        numeric = central_difference(lambda x, f=frame, P=P: P.localCoordinates(gtsam.Pose3(model.frame_pose(x, f))), q)
        assert_close_relative(J, numeric)


@pytest.mark.parametrize("seed", range(4))
def test_position_and_rotation_jacobians(model, seed):
    q, _, _ = random_state(seed)
    for unit in UNIT_NAMES:
        J_P, J_R = model.unit_jacobians(q, unit)
        assert_close_relative(J_P, central_difference(lambda x, u=unit: model.unit_pose(x, u)[:3, 3], q))
        # J_R maps q̇ to the world angular velocity: R(q + dq) ≈ Exp(J_R dq) R(q).
        R0 = model.unit_pose(q, unit)[:3, :3]

        def world_rotation_vector(x, u=unit, R0=R0):
            return pin.log3(model.unit_pose(x, u)[:3, :3] @ R0.T)

        assert_close_relative(J_R, central_difference(world_rotation_vector, q))


@pytest.mark.parametrize("seed", range(4))
def test_classical_acceleration_and_jdot_qdot(model, seed):
    """a = J_P q̈ + J̇_P q̇, with J̇_P q̇ = d/dt (J_P(q(t))) q̇ checked along q(t) = q + t v."""
    q, v, a = random_state(seed)
    for unit in UNIT_NAMES:
        frame = f"{unit}_imu"
        J = model.frame_jacobian(q, frame, reference="world_aligned")[:3]
        jdot = model.jdot_qdot(q, v, frame)
        h = 1e-6
        J_plus = model.frame_jacobian(q + h * v, frame, reference="world_aligned")[:3]
        J_minus = model.frame_jacobian(q - h * v, frame, reference="world_aligned")[:3]
        numeric_jdot = (J_plus - J_minus) / (2 * h) @ v
        assert_close_relative(jdot, numeric_jdot)
        np.testing.assert_allclose(model.unit_acceleration(q, v, a, unit), J @ a + jdot, atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_imu_predictions_follow_equation_1(model, seed):
    """Ω = Rᵀ J_R q̇ and f = Rᵀ(J_P q̈ + J̇_P q̇ − g) in the IMU frame (paper Eq. 1)."""
    q, v, a = random_state(seed)
    for unit in UNIT_NAMES:
        gyro, acc = model.imu_measurements(q, v, a, unit)
        frame = f"{unit}_imu"
        R = model.frame_pose(q, frame)[:3, :3]
        J = model.frame_jacobian(q, frame, reference="world_aligned")
        np.testing.assert_allclose(gyro, R.T @ J[3:] @ v, atol=1e-10)
        np.testing.assert_allclose(acc, R.T @ (J[:3] @ a + model.jdot_qdot(q, v, frame) - GRAVITY), atol=1e-9)


def test_static_accelerometer_reads_plus_g(model):
    q = THETA_M.copy()
    q[COORDINATE_INDEX["pelvis_ty"]] = 0.95
    for unit in UNIT_NAMES:
        gyro, acc = model.imu_measurements(q, np.zeros(N_DOF), np.zeros(N_DOF), unit)
        np.testing.assert_allclose(gyro, 0.0, atol=1e-12)
        assert np.linalg.norm(acc) == pytest.approx(9.81, rel=1e-12)
        R = model.frame_pose(q, f"{unit}_imu")[:3, :3]
        np.testing.assert_allclose(R @ acc, -GRAVITY, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_imu_measurement_jacobians_match_finite_differences(model, seed):
    q, v, a = random_state(seed)
    for unit in UNIT_NAMES:
        J = model.imu_measurement_jacobians(q, v, a, unit)

        def gyro(x, y, z, u=unit):
            return model.imu_measurements(x, y, z, u)[0]

        def acc(x, y, z, u=unit):
            return model.imu_measurements(x, y, z, u)[1]

        assert_close_relative(J.gyro_dq, central_difference(lambda x: gyro(x, v, a), q))
        assert_close_relative(J.gyro_dv, central_difference(lambda x: gyro(q, x, a), v))
        assert_close_relative(J.acc_dq, central_difference(lambda x: acc(x, v, a), q))
        assert_close_relative(J.acc_dv, central_difference(lambda x: acc(q, x, a), v))
        assert_close_relative(J.acc_da, central_difference(lambda x: acc(q, v, x), a))


@pytest.mark.parametrize("seed", range(3))
def test_inverse_geometry_recovers_a_gait_posture(model, seed):
    rng = np.random.default_rng(seed)
    q_true = THETA_M + rng.normal(0.0, 0.08, N_DOF)
    q_true[3:6] = [0.1, 0.92, 0.02]
    q_true[COORDINATE_INDEX["knee_angle_r"]] = -0.4 - 0.3 * rng.random()
    q_true[COORDINATE_INDEX["knee_angle_l"]] = -0.2 - 0.3 * rng.random()
    poses = model.unit_poses(q_true)
    q_est = model.inverse_geometry(poses)
    # The units' poses are reproduced exactly, whichever leg solution is found ...
    for unit, T in model.unit_poses(q_est).items():
        np.testing.assert_allclose(T, poses[unit], atol=1e-5)
    # ... and the pelvis, which the sacrum unit fixes alone, is recovered.
    np.testing.assert_allclose(q_est[:6], q_true[:6], atol=1e-6)
    # The knees stay on the flexed branch.
    assert q_est[COORDINATE_INDEX["knee_angle_r"]] < 0 and q_est[COORDINATE_INDEX["knee_angle_l"]] < 0


def test_inverse_geometry_refuses_unknown_units(model):
    with pytest.raises(ValueError, match="unknown unit"):
        model.inverse_geometry({"wrist": np.eye(4)})


def test_urdf_round_trip_reproduces_forward_kinematics(model, tmp_path):
    path = model.write_urdf(tmp_path / "model.urdf")
    urdf_model = pin.buildModelFromUrdf(str(path))
    urdf_data = urdf_model.createData()
    assert urdf_model.nq == N_DOF
    for seed in range(3):
        q, _, _ = random_state(seed)
        q_urdf = np.array([q[COORDINATE_INDEX[urdf_model.names[j]]] for j in range(1, urdf_model.njoints)])
        pin.framesForwardKinematics(urdf_model, urdf_data, q_urdf)
        for frame in ("sacrum", "heel_r", "heel_l_right", "toe_l", "knee_centre_r"):
            fid = urdf_model.getFrameId(frame)
            np.testing.assert_allclose(urdf_data.oMf[fid].homogeneous, model.frame_pose(q, frame), atol=1e-7)


def test_subject_geometry_changes_the_model():
    subject = Subject(femur_length_r=0.45)
    tall = LowerLimbModel(subject)
    q = np.zeros(N_DOF)
    hip = tall.point_position(q, "hip_centre_r")
    knee = tall.point_position(q, "knee_centre_r")
    assert np.linalg.norm(hip - knee) == pytest.approx(0.45)
