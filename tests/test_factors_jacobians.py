"""Every custom factor's analytic Jacobians against central differences on the manifold."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gaitsam.factors import check, fourier, keys, kinematic, marker, priors

from gaitsam.conventions import THETA_M, UNIT_NAMES
from gaitsam.model import LowerLimbModel

RNG = np.random.default_rng(42)


@pytest.fixture(scope="module")
def model() -> LowerLimbModel:
    return LowerLimbModel()


def random_pose(scale: float = 1.0) -> gtsam.Pose3:
    return gtsam.Pose3.Expmap(RNG.normal(0.0, scale, 6))


def assert_jacobians_match(factor, values, tol=1e-5):
    analytic = check.analytic_jacobians(factor, values)
    numerical = check.numerical_jacobians(factor, values)
    assert len(analytic) == len(factor.keys())
    for key, a, n in zip(factor.keys(), analytic, numerical):
        scale = max(1.0, float(np.max(np.abs(n))))
        assert np.max(np.abs(a - n)) < tol * scale, f"Jacobian of {keys.describe(key)} differs"


@pytest.mark.parametrize("units", [UNIT_NAMES, ("heel_l",)])
def test_kinematic_link_jacobians(model, units):
    k = 7
    q = THETA_M + RNG.normal(0.0, 0.3, 18)
    v = RNG.normal(0.0, 1.5, 18)
    values = gtsam.Values()
    values.insert(keys.Q(k), q)
    values.insert(keys.V(k), v)
    for u in units:
        values.insert(keys.X(u, k), gtsam.Pose3(model.frame_pose(q, f"{u}_imu")).compose(random_pose(0.1)))
        values.insert(keys.W(u, k), RNG.normal(0.0, 1.0, 3))
    factor = kinematic.kinematic_link_factor(model, units, k, kinematic.LinkSigmas())
    assert_jacobians_match(factor, values)


def test_kinematic_link_is_zero_on_forward_kinematics(model):
    q = THETA_M + RNG.normal(0.0, 0.2, 18)
    v = RNG.normal(0.0, 1.0, 18)
    poses = [gtsam.Pose3(model.frame_pose(q, f"{u}_imu")) for u in UNIT_NAMES]
    vels = [model.frame_velocity(q, v, f"{u}_imu")[0] for u in UNIT_NAMES]
    error, _ = kinematic.kinematic_link_error(model, UNIT_NAMES, q, v, poses, vels)
    assert np.max(np.abs(error)) < 1e-12


def test_bracelet_marker_jacobians():
    values = gtsam.Values()
    values.insert(keys.X("sacrum", 3), random_pose())
    values.insert(keys.M("sacrum", "left"), random_pose(0.3))
    factor = marker.bracelet_marker_factor(
        "sacrum", "left", 3, random_pose(), random_pose(0.2), np.eye(6) * 1e-4, kernel="none"
    )
    assert_jacobians_match(factor, values)


def test_bracelet_factor_agrees_with_fixed_prior_factor():
    """At the calibrated bracelet the variable form and the built-in prior give the same cost."""
    v_T_imu, v_T_m, X = random_pose(0.2), random_pose(0.2), random_pose()
    imu_T_m = v_T_imu.inverse().compose(v_T_m)
    z = X.compose(imu_T_m).compose(random_pose(0.05))
    cov = marker.marker_sigmas(0.02, 0.005)
    values = gtsam.Values()
    values.insert(keys.X("heel_r", 0), X)
    values.insert(keys.M("heel_r", "right"), v_T_m)
    variable = marker.bracelet_marker_factor("heel_r", "right", 0, z, v_T_imu, cov, kernel="none")
    fixed = marker.marker_prior_factor("heel_r", 0, z, imu_T_m, cov, kernel="none")
    assert variable.error(values) == pytest.approx(fixed.error(values), rel=1e-3)
    # Both vanish when the observation is exactly the prediction.
    exact = marker.marker_prior_factor("heel_r", 0, X.compose(imu_T_m), imu_T_m, cov, kernel="none")
    assert exact.error(values) < 1e-18


def test_robust_kernel_bounds_a_flip():
    X, imu_T_m = random_pose(), random_pose(0.2)
    flipped = X.compose(imu_T_m).compose(gtsam.Pose3(gtsam.Rot3.Rx(np.deg2rad(60.0)), np.zeros(3)))
    cov = marker.marker_sigmas(np.deg2rad(2.0), 0.005)
    values = gtsam.Values()
    values.insert(keys.X("heel_r", 0), X)
    gaussian = marker.marker_prior_factor("heel_r", 0, flipped, imu_T_m, cov, kernel="none").error(values)
    huber = marker.marker_prior_factor("heel_r", 0, flipped, imu_T_m, cov, kernel="huber").error(values)
    cauchy = marker.marker_prior_factor("heel_r", 0, flipped, imu_T_m, cov, kernel="cauchy").error(values)
    assert cauchy < huber < 0.2 * gaussian


def test_choose_ippe_solution_picks_the_prediction():
    truth = random_pose().matrix()
    flip = truth @ gtsam.Pose3(gtsam.Rot3.Ry(0.8), np.zeros(3)).matrix()
    cov = marker.marker_sigmas(0.03, 0.005)
    chosen, flipped = marker.choose_ippe_solution(flip, truth, truth, cov)
    assert flipped and np.allclose(chosen, truth)
    chosen, flipped = marker.choose_ippe_solution(truth, np.full((4, 4), np.nan), flip, cov)
    assert not flipped


def test_marker_sigmas_stretch_along_the_camera_ray():
    w_T_marker = np.eye(4)
    w_T_camera = np.eye(4)
    w_T_camera[:3, 3] = [-3.0, 0.0, 0.0]  # camera behind, looking along +X
    cov = marker.marker_sigmas(0.01, 0.002, w_T_camera=w_T_camera, w_T_marker=w_T_marker, depth_factor=4.0)
    assert cov[3, 3] == pytest.approx(16 * 0.002**2)
    assert cov[4, 4] == pytest.approx(0.002**2)
    worse = marker.marker_sigmas(0.01, 0.002, reproj_error=2.0, reference_reproj_error=0.5)
    assert worse[0, 0] == pytest.approx((4 * 0.01) ** 2)


@pytest.mark.parametrize("harmonics", [1, 4])
def test_fourier_jacobians(harmonics):
    n = fourier.coefficient_dimension(harmonics)
    values = gtsam.Values()
    values.insert(keys.Q(5), RNG.normal(size=18))
    values.insert(keys.V(5), RNG.normal(size=18))
    values.insert(keys.C(1), RNG.normal(size=n))
    values.insert(keys.C(2), RNG.normal(size=n))
    values.insert(keys.P(5), np.array([1.3, 5.9]))
    factor = fourier.fourier_factor(5, 1, 0.3, harmonics, np.full(18, 0.05), np.full(18, 0.5))
    assert_jacobians_match(factor, values)


def test_fourier_series_fits_a_periodic_trajectory():
    harmonics = 3
    phase = np.linspace(0.0, 4 * np.pi, 200)
    true = RNG.normal(size=fourier.coefficient_dimension(harmonics))
    q = np.stack([fourier.series(true, p, harmonics) for p in phase])
    fitted = fourier.fit_coefficients(q, phase, harmonics)
    assert np.allclose(fitted, true, atol=1e-6)
    # On its own series, with q̇ = ω ∂q/∂φ, the factor's error is zero.
    omega = 6.0
    b1 = fourier.basis(phase[7], harmonics)[1]
    v = omega * (b1 @ true.reshape(-1, 18))
    e, _ = fourier.fourier_error(q[7], v, true, true, np.array([phase[7], omega]), 0.5, harmonics)
    assert np.max(np.abs(e)) < 1e-9


def test_knee_limit_is_one_sided():
    limit = np.deg2rad(-5.0)
    q = THETA_M.copy()
    q[9] = np.deg2rad(10.0)  # right knee hyperextended by 15° past the limit
    e, H = priors.knee_limit_error(q, limit, True)
    assert e[0] == pytest.approx(np.deg2rad(15.0)) and e[1] == 0.0
    assert H[0, 9] == 1.0 and H[1].sum() == 0.0
    values = gtsam.Values()
    values.insert(keys.Q(0), q)
    assert_jacobians_match(priors.knee_limit_factor(0, limit, np.deg2rad(1.0)), values)


def test_motion_prior_matches_the_gaussian_process_cost():
    dt, S = 1.0 / 60.0, np.linspace(1.0, 20.0, 18)
    values = gtsam.Values()
    x = RNG.normal(size=(4, 18))
    for key, value in zip((keys.Q(0), keys.V(0), keys.Q(1), keys.V(1)), x):
        values.insert(key, value)
    r = np.concatenate([x[2] - x[0] - dt * x[1], x[3] - x[1]])
    Q = np.zeros((36, 36))  # S_i ⊗ [[Δt³/3, Δt²/2], [Δt²/2, Δt]] per DoF
    for i in range(18):
        idx = [i, 18 + i]
        Q[np.ix_(idx, idx)] = S[i] * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    factor = priors.motion_prior(0, dt, S)
    assert factor.error(values) == pytest.approx(0.5 * r @ np.linalg.solve(Q, r), rel=1e-9)
    # Linearised at any point, the linear factor reproduces the same quadratic.
    assert factor.linearize(values).error(values.zeroVectors()) == pytest.approx(factor.error(values), rel=1e-9)


def test_mean_angle_prior_pulls_the_legs_only():
    sigmas = np.concatenate([np.full(6, np.inf), np.full(12, 0.1)])
    q = THETA_M.copy()
    q[:6] = RNG.normal(size=6)  # the pelvis is free
    values = gtsam.Values()
    values.insert(keys.Q(2), q)
    factor = priors.mean_angle_prior(2, sigmas)
    assert factor.error(values) == pytest.approx(0.0, abs=1e-20)
    q[10] += 0.1
    values.update(keys.Q(2), q)
    assert factor.error(values) == pytest.approx(0.5, rel=1e-9)


def test_phase_factor_integrates_frequency():
    values = gtsam.Values()
    values.insert(keys.P(0), np.array([0.5, 6.0]))
    values.insert(keys.P(1), np.array([0.5 + 0.1 * 6.0, 6.0]))
    assert fourier.phase_factor(0, 0.1, 0.01, 0.1).error(values) == pytest.approx(0.0, abs=1e-20)
    walk = fourier.coefficient_random_walk(0, 2.0, 1, 0.1)
    values.insert(keys.C(0), np.zeros(54))
    values.insert(keys.C(1), np.full(54, 0.1 * np.sqrt(2.0)))
    assert walk.error(values) == pytest.approx(0.5 * 54, rel=1e-9)


def test_phase_only_factor_jacobian():
    harmonics = 4
    c = RNG.normal(size=fourier.coefficient_dimension(harmonics))
    factor = fourier.phase_only_factor(3, RNG.normal(size=18), RNG.normal(size=18), c, harmonics, np.full(36, 0.1))
    values = gtsam.Values()
    values.insert(keys.P(3), np.array([2.1, 5.5]))
    assert_jacobians_match(factor, values)


def test_series_prior_factor_is_the_fixed_series_residual():
    q_f, v_f = RNG.normal(size=18), RNG.normal(size=18)
    factor = fourier.series_prior_factor(0, q_f, v_f, np.full(18, 0.1), np.full(18, 1.0))
    values = gtsam.Values()
    values.insert(keys.Q(0), q_f + 0.1)
    values.insert(keys.V(0), v_f)
    assert factor.error(values) == pytest.approx(0.5 * 18, rel=1e-9)


def test_vectorised_marker_covariances_match_the_scalar_form():
    poses = np.stack([random_pose().matrix() for _ in range(4)])
    camera = np.array([-3.0, 0.5, 0.2])
    reproj = np.array([0.1, 0.9, np.nan, 2.0])
    many = marker.marker_covariances(0.02, 0.002, reproj, poses, np.tile(camera, (4, 1)), depth_factor=5.0)
    w_T_camera = np.eye(4)
    w_T_camera[:3, 3] = camera
    for i in range(4):
        one = marker.marker_sigmas(
            0.02, 0.002, reproj_error=reproj[i], w_T_camera=w_T_camera, w_T_marker=poses[i], depth_factor=5.0
        )
        assert np.allclose(many[i], one, rtol=1e-12, atol=1e-18)


def test_batched_kinematic_link_equals_the_custom_factors(model):
    """KinematicLinkBatch (linearised outside GTSAM) gives the CustomFactors' error and Gaussian factors."""
    nodes = [2, 3]
    values = gtsam.Values()
    graph = gtsam.NonlinearFactorGraph()
    sigmas = kinematic.LinkSigmas(rotation=0.05, position=0.01, velocity=0.3)
    for k in nodes:
        q = THETA_M + RNG.normal(0.0, 0.3, 18)
        values.insert(keys.Q(k), q)
        values.insert(keys.V(k), RNG.normal(0.0, 1.5, 18))
        for u in UNIT_NAMES:
            values.insert(keys.X(u, k), gtsam.Pose3(model.frame_pose(q, f"{u}_imu")).compose(random_pose(0.1)))
            values.insert(keys.W(u, k), RNG.normal(0.0, 1.0, 3))
        for f in kinematic.kinematic_link_factors(model, UNIT_NAMES, k, sigmas):
            graph.add(f)
    batch = kinematic.KinematicLinkBatch(model, UNIT_NAMES, nodes, sigmas)
    assert batch.error(values) == pytest.approx(graph.error(values), rel=1e-10)
    linear = gtsam.GaussianFactorGraph()
    batch.linearize(values, linear)
    reference = graph.linearize(values)
    ordering = gtsam.Ordering()
    for key in values.keys():
        ordering.push_back(key)
    A, b = linear.jacobian(ordering)
    A_ref, b_ref = reference.jacobian(ordering)
    # Same normal equations (the row split differs).
    assert np.allclose(A.T @ A, A_ref.T @ A_ref, atol=1e-8 * np.abs(A_ref.T @ A_ref).max())
    assert np.allclose(A.T @ b, A_ref.T @ b_ref, atol=1e-8 * np.abs(A_ref.T @ b_ref).max())
