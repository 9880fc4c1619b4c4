"""The single source of truth: orders, signs, quaternions and twists."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam import conventions as c


def test_coordinate_order_is_the_design_order():
    assert c.COORDINATE_NAMES[:6] == (
        "pelvis_tilt",
        "pelvis_list",
        "pelvis_rotation",
        "pelvis_tx",
        "pelvis_ty",
        "pelvis_tz",
    )
    assert c.COORDINATE_NAMES[6:12] == tuple(f"{j}_r" for j in c.LEG_JOINT_NAMES)
    assert c.COORDINATE_NAMES[12:] == tuple(f"{j}_l" for j in c.LEG_JOINT_NAMES)
    assert len(set(c.COORDINATE_NAMES)) == 18


def test_paper_order_round_trip_and_groups():
    q = np.arange(18.0)
    theta = c.to_paper_order(q)
    np.testing.assert_array_equal(c.from_paper_order(theta), q)
    # θ7–θ12 are the left leg, θ13–θ18 the right leg (Sec. II.A).
    assert all(name.endswith("_l") for name in c.PAPER_ORDER[6:12])
    assert all(name.endswith("_r") for name in c.PAPER_ORDER[12:])
    assert set(c.PAPER_ORDER) == set(c.COORDINATE_NAMES)


def test_theta_m_is_the_papers_mean_angles():
    # 13, 8, 11, 16, 1, 6 deg per leg, knee in flexion (OpenSim negative), abduction (adduction negative).
    np.testing.assert_allclose(np.rad2deg(c.THETA_M[6:12]), [13, -8, 11, -16, 1, 6])
    np.testing.assert_allclose(c.THETA_M[6:12], c.THETA_M[12:])


def test_clinical_sign_map_is_an_involution():
    q = np.random.default_rng(0).normal(size=(5, 18))
    np.testing.assert_allclose(c.clinical_to_opensim(c.opensim_to_clinical(q)), q)
    assert c.CLINICAL_SIGN["knee_angle_r"] == -1.0


def test_clinical_pelvis_mirrors_left_and_right():
    q = np.zeros(18)
    q[c.COORDINATE_INDEX["pelvis_list"]] = 0.1  # drops the right hip
    q[c.COORDINATE_INDEX["pelvis_rotation"]] = 0.2  # brings the right hip forward
    r = c.clinical_pelvis(q, "r")
    l = c.clinical_pelvis(q, "l")
    assert r[1] == pytest.approx(-0.1) and l[1] == pytest.approx(0.1)
    assert r[2] == pytest.approx(0.2) and l[2] == pytest.approx(-0.2)
    with pytest.raises(ValueError):
        c.clinical_pelvis(q, "x")


def test_quaternion_order_conversions():
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1])
    q_xyzw = R.as_quat()
    q_wxyz = c.quat_xyzw_to_wxyz(q_xyzw)
    assert q_wxyz[0] == pytest.approx(q_xyzw[3])
    np.testing.assert_allclose(c.quat_to_matrix(q_wxyz), R.as_matrix(), atol=1e-12)
    back = c.matrix_to_quat(R.as_matrix())
    np.testing.assert_allclose(np.abs(back @ q_wxyz), 1.0, atol=1e-12)
    assert back[0] >= 0


def test_quaternion_sign_is_aligned_with_the_reference():
    q = np.array([0.9, 0.1, 0.3, np.sqrt(1 - 0.81 - 0.01 - 0.09)])
    np.testing.assert_allclose(c.quat_align_sign(-q, q), q)
    np.testing.assert_allclose(c.quat_align_sign(q, q), q)


def test_pose_round_trip():
    rng = np.random.default_rng(1)
    R = Rotation.random(4, random_state=2).as_matrix()
    p = rng.normal(size=(4, 3))
    T = c.pose_matrix(R, p)
    p2, q2 = c.pose_to_position_quat(T)
    np.testing.assert_allclose(c.pose_from_position_quat(p2, q2), T, atol=1e-12)


def test_twist_order_conversion_is_its_own_inverse():
    xi = np.arange(6.0)
    np.testing.assert_array_equal(c.pin_to_gtsam_twist(xi), [3, 4, 5, 0, 1, 2])
    np.testing.assert_array_equal(c.gtsam_to_pin_twist(c.pin_to_gtsam_twist(xi)), xi)
    np.testing.assert_array_equal(xi[c.PIN_TO_GTSAM_TWIST_PERMUTATION], c.pin_to_gtsam_twist(xi))


def test_display_units():
    q = np.zeros(18)
    q[c.COORDINATE_INDEX["pelvis_tx"]] = 0.01
    q[c.COORDINATE_INDEX["knee_angle_r"]] = np.pi / 2
    d = c.coordinates_to_display(q)
    assert d[c.COORDINATE_INDEX["pelvis_tx"]] == pytest.approx(1.0)  # cm
    assert d[c.COORDINATE_INDEX["knee_angle_r"]] == pytest.approx(90.0)  # deg
    deg = c.coordinates_to_degrees(q)
    np.testing.assert_allclose(c.coordinates_from_degrees(deg), q)
    assert deg[c.COORDINATE_INDEX["pelvis_tx"]] == pytest.approx(0.01)  # .mot keeps metres
