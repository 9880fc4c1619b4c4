"""Every Python residual's analytic Jacobians against central differences on the manifold,
and the built-in and linear factors against their closed forms."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gaitsam.factors import adapter, check, fourier, geometry, keys, kinematic, marker, priors

from gaitsam.conventions import THETA_M, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.series import evaluate_series, fit_series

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


def link_values(model, units, nodes):
    values = gtsam.Values()
    for k in nodes:
        q = THETA_M + RNG.normal(0.0, 0.3, 18)
        values.insert(keys.Q(k), q)
        values.insert(keys.V(k), RNG.normal(0.0, 1.5, 18))
        for u in units:
            values.insert(keys.X(u, k), gtsam.Pose3(model.frame_pose(q, f"{u}_imu")).compose(random_pose(0.1)))
            values.insert(keys.W(u, k), RNG.normal(0.0, 1.0, 3))
    return values


# --------------------------------------------------------------------------- kinematic link
@pytest.mark.parametrize("units", [UNIT_NAMES, ("heel_l",)])
def test_kinematic_link_jacobians(model, units):
    values = link_values(model, units, [7])
    family = kinematic.LinkFamily(kinematic.LinkConfig(), model, units)
    for residual in family.node(7, values).residuals:
        assert_jacobians_match(adapter.custom_factor(residual), values)


def test_kinematic_link_is_zero_on_forward_kinematics(model):
    q = THETA_M + RNG.normal(0.0, 0.2, 18)
    v = RNG.normal(0.0, 1.0, 18)
    values = gtsam.Values()
    values.insert(keys.Q(0), q)
    values.insert(keys.V(0), v)
    for u in UNIT_NAMES:
        values.insert(keys.X(u, 0), gtsam.Pose3(model.frame_pose(q, f"{u}_imu")))
        values.insert(keys.W(u, 0), model.frame_velocity(q, v, f"{u}_imu")[0])
    family = kinematic.LinkFamily(kinematic.LinkConfig(), model, UNIT_NAMES)
    for residual in family.node(0, values).residuals:
        e, _ = residual.evaluate(values)
        assert np.max(np.abs(e)) < 1e-12


def test_batched_kinematic_link_equals_one_residual_at_a_time(model):
    """KinematicLinkBatch (vectorised, one Pinocchio pass per node) gives the per-residual error and normal equations."""
    nodes = [2, 3]
    values = link_values(model, UNIT_NAMES, nodes)
    family = kinematic.LinkFamily(kinematic.LinkConfig(rotation_sigma_deg=3.0), model, UNIT_NAMES)
    residuals = [r for k in nodes for r in family.node(k, values).residuals]
    batch = kinematic.KinematicLinkBatch(residuals)
    one_by_one = adapter.GenericBatch(residuals)
    assert batch.error(values) == pytest.approx(one_by_one.error(values), rel=1e-10)
    linear, reference = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
    batch.linearize(values, linear)
    one_by_one.linearize(values, reference)
    ordering = gtsam.Ordering()
    for key in values.keys():
        ordering.push_back(key)
    A, b = linear.jacobian(ordering)
    A_ref, b_ref = reference.jacobian(ordering)
    # Same normal equations (the row split differs).
    assert np.allclose(A.T @ A, A_ref.T @ A_ref, atol=1e-8 * np.abs(A_ref.T @ A_ref).max())
    assert np.allclose(A.T @ b, A_ref.T @ b_ref, atol=1e-8 * np.abs(A_ref.T @ b_ref).max())


# --------------------------------------------------------------------------- markers
@pytest.mark.parametrize("variable", ["bracelet", "camera", "both"])
def test_marker_residual_jacobians(variable):
    values = gtsam.Values()
    values.insert(keys.X("sacrum", 3), random_pose())
    bracelet_key = camera_key = None
    if variable in ("bracelet", "both"):
        bracelet_key = keys.M("sacrum", "left", 1)
        values.insert(bracelet_key, random_pose(0.3))
    if variable in ("camera", "both"):
        camera_key = keys.E(0, 1)
        values.insert(camera_key, random_pose())
    residual = marker.MarkerResidual(
        keys.X("sacrum", 3),
        random_pose().matrix(),
        random_pose(0.2).matrix(),
        gtsam.noiseModel.Gaussian.Covariance(np.eye(6) * 1e-4),
        bracelet_key=bracelet_key,
        camera_key=camera_key,
    )
    assert_jacobians_match(adapter.custom_factor(residual), values)


def test_marker_residual_agrees_with_the_built_in_prior_at_the_calibration():
    """At the calibrated bracelet and camera, the variable form and the built-in prior give the same cost."""
    v_T_imu, v_T_m, X, w_T_c = random_pose(0.2), random_pose(0.2), random_pose(), random_pose()
    imu_T_m = v_T_imu.inverse().compose(v_T_m)
    z = X.compose(imu_T_m).compose(random_pose(0.05))
    cov = np.diag(np.r_[np.full(3, 0.02**2), np.full(3, 0.005**2)])
    values = gtsam.Values()
    values.insert(keys.X("heel_r", 0), X)
    values.insert(keys.M("heel_r", "right"), v_T_m)
    values.insert(keys.E(0), w_T_c)
    variable = marker.MarkerResidual(
        keys.X("heel_r", 0),
        w_T_c.inverse().compose(z).matrix(),
        v_T_imu.inverse().matrix(),
        gtsam.noiseModel.Gaussian.Covariance(cov),
        bracelet_key=keys.M("heel_r", "right"),
        camera_key=keys.E(0),
    )
    Ad = imu_T_m.AdjointMap()
    fixed = gtsam.PriorFactorPose3(
        keys.X("heel_r", 0), z.compose(imu_T_m.inverse()), gtsam.noiseModel.Gaussian.Covariance(Ad @ cov @ Ad.T)
    )
    assert adapter.error(variable, values) == pytest.approx(fixed.error(values), rel=1e-3)


def test_robust_kernel_bounds_a_flip():
    X, imu_T_m = random_pose(), random_pose(0.2)
    flipped = X.compose(imu_T_m).compose(gtsam.Pose3(gtsam.Rot3.Rx(np.deg2rad(60.0)), np.zeros(3)))
    cov = np.diag(np.r_[np.full(3, np.deg2rad(2.0) ** 2), np.full(3, 0.005**2)])
    values = gtsam.Values()
    values.insert(keys.X("heel_r", 0), X)

    def error(kernel):
        noise = marker.robust_noise(cov, kernel, 1.345)
        return gtsam.PriorFactorPose3(keys.X("heel_r", 0), flipped.compose(imu_T_m.inverse()), noise).error(values)

    assert error("cauchy") < error("huber") < 0.2 * error("none")


def test_flip_choice_picks_the_solution_that_fits_the_prediction():
    truth = np.stack([random_pose().matrix() for _ in range(3)])
    flip = truth @ gtsam.Pose3(gtsam.Rot3.Ry(0.8), np.zeros(3)).matrix()
    info = np.tile(np.linalg.inv(np.diag(np.r_[np.full(3, 0.03**2), np.full(3, 0.005**2)])), (3, 1, 1))
    alternative = truth.copy()
    alternative[2] = np.nan  # no second solution: kept
    chosen, flipped = marker.choose_ippe_solutions(flip, alternative, truth, info)
    assert flipped.tolist() == [True, True, False]
    assert np.allclose(chosen[:2], truth[:2]) and np.allclose(chosen[2], flip[2])
    # A prediction close to the main solution never flips it.
    _, flipped = marker.choose_ippe_solutions(truth, flip, truth, info)
    assert not flipped.any()


def test_marker_noise_stretches_along_the_camera_ray():
    noise = marker.MarkerNoise(rotation_sigma=0.01, position_sigma=0.002, reference_reproj_px=0.5, depth_factor=4.0)
    cov = noise.covariances(np.array([np.nan]), np.eye(4)[None], np.array([[-3.0, 0.0, 0.0]]))[0]
    assert cov[3, 3] == pytest.approx(16 * 0.002**2)
    assert cov[4, 4] == pytest.approx(0.002**2)
    worse = noise.covariances(np.array([2.0]), np.eye(4)[None])[0]
    assert worse[0, 0] == pytest.approx((4 * 0.01) ** 2)
    # The one conversion of the config's degrees and metres.
    assert marker.MarkerConfig(rotation_sigma_deg=2.0).noise().rotation_sigma == pytest.approx(np.deg2rad(2.0))


# --------------------------------------------------------------------------- Fourier
@pytest.mark.parametrize("harmonics", [1, 4])
def test_fourier_jacobians(harmonics):
    n = fourier.coefficient_dimension(harmonics)
    values = gtsam.Values()
    values.insert(keys.Q(5), RNG.normal(size=18))
    values.insert(keys.V(5), RNG.normal(size=18))
    values.insert(keys.C(1), RNG.normal(size=n))
    values.insert(keys.C(2), RNG.normal(size=n))
    values.insert(keys.P(5), np.array([1.3, 5.9]))
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(18, 0.05), np.full(18, 0.5)])
    residual = fourier.FourierResidual(5, 1, 0.3, harmonics, noise)
    assert_jacobians_match(adapter.custom_factor(residual), values)


def test_fourier_residual_is_zero_on_its_own_series():
    harmonics = 3
    phase = np.linspace(0.0, 4 * np.pi, 200)
    true = RNG.normal(size=(1 + 2 * harmonics, 18))
    q = evaluate_series(true, phase, harmonics)
    assert np.allclose(fit_series(phase, q, harmonics), true, atol=1e-6)
    omega = 6.0
    v = omega * evaluate_series(true, phase[7], harmonics, 1)
    c = true.reshape(-1)
    e, _ = fourier.fourier_error(q[7], v, c, c, np.array([phase[7], omega]), 0.5, harmonics)
    assert np.max(np.abs(e)) < 1e-9


def test_phase_factor_integrates_frequency():
    values = gtsam.Values()
    values.insert(keys.P(0), np.array([0.5, 6.0]))
    values.insert(keys.P(1), np.array([0.5 + 0.1 * 6.0, 6.0]))
    assert fourier.phase_factor(0, 0.1, 0.01, 0.1).error(values) == pytest.approx(0.0, abs=1e-20)
    walk = fourier.coefficient_random_walk(0, 2.0, 1, 0.1)
    values.insert(keys.C(0), np.zeros(54))
    values.insert(keys.C(1), np.full(54, 0.1 * np.sqrt(2.0)))
    assert walk.error(values) == pytest.approx(0.5 * 54, rel=1e-9)


def test_a_residual_held_at_its_other_variables_is_linear_where_it_says_so():
    """The Fourier residual with its series fixed is a linear prior on (q, q̇), exactly."""
    harmonics = 2
    n = fourier.coefficient_dimension(harmonics)
    values = gtsam.Values()
    for key, value in (
        (keys.Q(0), RNG.normal(size=18)),
        (keys.V(0), RNG.normal(size=18)),
        (keys.C(0), RNG.normal(size=n)),
        (keys.C(1), RNG.normal(size=n)),
        (keys.P(0), np.array([0.7, 5.0])),
    ):
        values.insert(key, value)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(36, 0.1))
    residual = fourier.FourierResidual(0, 0, 0.4, harmonics, noise)
    on_trajectory = adapter.restrict(residual, values, {keys.Q(0), keys.V(0)})
    assert isinstance(on_trajectory, gtsam.LinearContainerFactor)
    moved = gtsam.Values(values)
    moved.update(keys.Q(0), values.atVector(keys.Q(0)) + 0.3)
    assert on_trajectory.error(moved) == pytest.approx(adapter.error(residual, moved), rel=1e-9)
    on_series = adapter.restrict(residual, values, {keys.C(0), keys.C(1), keys.P(0)})
    assert isinstance(on_series, adapter.Restricted) and on_series.keys == [keys.C(0), keys.C(1), keys.P(0)]
    assert_jacobians_match(adapter.custom_factor(on_series), keys.subset(values, on_series.keys))


# --------------------------------------------------------------------------- priors
def test_knee_limit_is_one_sided():
    limit = np.deg2rad(-5.0)
    q = THETA_M.copy()
    q[9] = np.deg2rad(10.0)  # right knee hyperextended by 15° past the limit
    e, H = priors.knee_limit_error(q, limit, True)
    assert e[0] == pytest.approx(np.deg2rad(15.0)) and e[1] == 0.0
    assert H[0, 9] == 1.0 and H[1].sum() == 0.0
    values = gtsam.Values()
    values.insert(keys.Q(0), q)
    residual = priors.KneeLimitResidual(0, limit, gtsam.noiseModel.Isotropic.Sigma(2, np.deg2rad(1.0)))
    assert_jacobians_match(adapter.custom_factor(residual), values)
    # Far inside the limit the family leaves the hinge out.
    family = priors.KneeLimitFamily(priors.KneeLimitConfig(limit_deg=-5.0))
    assert len(family.node(0, values)) == 1
    values.update(keys.Q(0), THETA_M)  # knees flexed 16°: within 25° of the limit
    assert len(family.node(0, values)) == 1
    bent = THETA_M.copy()
    bent[[9, 15]] = np.deg2rad(-60.0)
    values.update(keys.Q(0), bent)
    assert len(family.node(0, values)) == 0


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


# --------------------------------------------------------------------------- the adapter
def test_three_forms_of_a_robust_residual_agree():
    """CustomFactor, Python linearisation and a frozen LinearContainerFactor: one residual, one answer."""
    values = gtsam.Values()
    values.insert(keys.X("heel_l", 0), random_pose())
    values.insert(keys.M("heel_l", "left"), random_pose(0.2))
    cov = np.diag(np.r_[np.full(3, 0.02**2), np.full(3, 0.003**2)])
    residual = marker.MarkerResidual(
        keys.X("heel_l", 0),
        random_pose().matrix(),
        random_pose(0.2).matrix(),
        marker.robust_noise(cov, "cauchy", 1.0),
        bracelet_key=keys.M("heel_l", "left"),
    )
    custom = adapter.custom_factor(residual)
    assert adapter.error(residual, values) == pytest.approx(custom.error(values), rel=1e-12)
    A, b = adapter.linearize(residual, values).jacobian()
    A_ref, b_ref = custom.linearize(values).jacobian()
    assert np.allclose(A.T @ A, A_ref.T @ A_ref) and np.allclose(A.T @ b, A_ref.T @ b_ref)
    (frozen,) = adapter.linear_container_factors(adapter.GenericBatch([residual]), values)[0]
    assert frozen.linearize(values).error(values.zeroVectors()) == pytest.approx(
        custom.linearize(values).error(values.zeroVectors()), rel=1e-9
    )


def test_vectorised_se3_maps_match_gtsam():
    T = np.stack([random_pose(0.8).matrix() for _ in range(30)])
    T[0] = np.eye(4)
    T[1, :3, :3] = gtsam.Rot3.Rx(np.pi - 1e-5).matrix()  # near the log's singular angle
    reference = np.stack([gtsam.Pose3.Logmap(gtsam.Pose3(t)) for t in T])
    assert np.allclose(geometry.pose_logmap(T), reference, rtol=0, atol=1e-6)
    assert np.allclose(geometry.pose_adjoints(T), [gtsam.Pose3(t).AdjointMap() for t in T], atol=1e-12)
    xi = np.concatenate([reference[2:], RNG.normal(size=(5, 6)) * np.r_[1e-7, 1e-7, 1e-7, 1, 1, 1]])
    derivative = np.stack([gtsam.Pose3.LogmapDerivative(x) for x in xi])
    assert np.allclose(geometry.pose_logmap_derivative(xi), derivative, rtol=1e-9, atol=1e-8)
    A, B = T[2:12], T[12:22]
    relative = [gtsam.Pose3(a).between(gtsam.Pose3(b)).matrix() for a, b in zip(A, B)]
    assert np.allclose(geometry.relative_poses(A, B), relative, atol=1e-12)
    assert np.allclose(geometry.inverse_poses(A), np.linalg.inv(A), atol=1e-12)
