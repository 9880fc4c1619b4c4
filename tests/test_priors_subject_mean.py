"""c1 towards the subject's own mean posture (``mean_angle.subject_mean``): known answers.

On a linear problem where each node's q is measured directly, z_k = q_k + N(0, σ_z²),
the hierarchical c1 (q_k − μ ~ N(0, σ_c²), μ ~ N(θ_M, σ_μ²)) has a closed-form
posterior: integrating q_k out, z_k − μ ~ N(0, σ_z² + σ_c²), so per joint

    precision(μ) = 1/σ_μ² + n/(σ_z² + σ_c²),
    E[μ] = (θ_M/σ_μ² + Σ z_k/(σ_z² + σ_c²)) / precision(μ),
    E[q_k] = (z_k/σ_z² + E[μ]/σ_c²) / (1/σ_z² + 1/σ_c²).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gaitsam.factors import keys
from gaitsam.factors.priors import MeanAngleConfig, MeanAngleFamily, vector_prior

from gaitsam.config import ConfigError
from gaitsam.conventions import N_DOF, THETA_M

N_NODES = 40
SIGMA_Z = np.deg2rad(3.0)
LEG = slice(6, N_DOF)


def _solve(family: MeanAngleFamily, z: np.ndarray) -> tuple[gtsam.Values, gtsam.Marginals]:
    """Every node's measurement ``z_k`` (prior on q_k) with the family's variables, node factors and anchor."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, zk in enumerate(z):
        values.insert(keys.Q(k), np.zeros(N_DOF))
        for key, value in family.variables(k, values, first=k == 0).items():
            values.insert(key, value)
        graph.add(vector_prior(keys.Q(k), zk, SIGMA_Z))
        for f in family.node(k, values).factors:
            graph.add(f)
    for f in family.anchor(0, values).factors:
        graph.add(f)
    # Every factor is linear: one Gauss-Newton step is the exact solution.
    solution = values.retract(graph.linearize(values).optimize())
    return solution, gtsam.Marginals(graph, solution)


def _hierarchical(subject_sigma_deg, chain_sigma_deg: float = 0.0) -> MeanAngleConfig:
    """c1 with σ 5° on every leg joint (R_θ = 1) towards μ."""
    return MeanAngleConfig(
        sigma_deg=5.0,
        relative_variances=[1.0] * 6,
        subject_mean=True,
        subject_sigma_deg=subject_sigma_deg,
        subject_chain_sigma_deg=chain_sigma_deg,
    )


def _posture_far_from_theta_m(rng) -> np.ndarray:
    """Measured postures around a mean 15° away from θ_M on every leg joint, with a gait-like swing."""
    phase = np.linspace(0.0, 2.0 * np.pi, N_NODES, endpoint=False)
    offset = np.deg2rad(15.0) * np.tile([1.0, -1.0, 1.0, -1.0, 1.0, -1.0], 2)
    q = THETA_M + np.concatenate([np.zeros(6), offset])
    swing = np.deg2rad(20.0) * np.sin(phase)[:, None] * np.ones(N_DOF)
    return q + swing + SIGMA_Z * rng.standard_normal((N_NODES, N_DOF))


def test_subject_mean_posterior_is_the_analytic_one_and_removes_the_bias_of_theta_m():
    rng = np.random.default_rng(4)
    z = _posture_far_from_theta_m(rng)
    config = _hierarchical(8.0)
    family = MeanAngleFamily(config, node_rate_hz=60.0)
    sigma_c, sigma_mu = np.deg2rad(5.0), np.deg2rad(8.0)

    solution, marginals = _solve(family, z)

    precision = 1.0 / sigma_mu**2 + N_NODES / (SIGMA_Z**2 + sigma_c**2)
    mu = (THETA_M[LEG] / sigma_mu**2 + z[:, LEG].sum(axis=0) / (SIGMA_Z**2 + sigma_c**2)) / precision
    np.testing.assert_allclose(solution.atVector(keys.U(0)), mu, atol=1e-9)
    np.testing.assert_allclose(np.diag(marginals.marginalCovariance(keys.U(0))), 1.0 / precision, rtol=1e-6)
    q = np.stack([solution.atVector(keys.Q(k)) for k in range(N_NODES)])
    expected = (z[:, LEG] / SIGMA_Z**2 + mu / sigma_c**2) / (1.0 / SIGMA_Z**2 + 1.0 / sigma_c**2)
    np.testing.assert_allclose(q[:, LEG], expected, atol=1e-9)
    np.testing.assert_allclose(q[:, :6], z[:, :6], atol=1e-9)  # c1 leaves the pelvis alone

    # The paper's c1 pulls every node towards θ_M: the mean posture is biased by
    # σ_z²/(σ_z² + σ_c²) of its 15° offset (4.0°); the subject's own mean leaves under 0.1°.
    plain = MeanAngleFamily(MeanAngleConfig(sigma_deg=5.0, relative_variances=[1.0] * 6), node_rate_hz=60.0)
    old, _ = _solve(plain, z)
    q_old = np.stack([old.atVector(keys.Q(k)) for k in range(N_NODES)])
    bias_old = (q_old - z)[:, LEG].mean(axis=0)
    shrink = SIGMA_Z**2 / (SIGMA_Z**2 + sigma_c**2)
    np.testing.assert_allclose(bias_old, -shrink * (z[:, LEG].mean(axis=0) - THETA_M[LEG]), atol=1e-9)
    assert np.all(np.rad2deg(np.abs(bias_old)) > 3.5)
    assert np.all(np.rad2deg(np.abs((q - z)[:, LEG].mean(axis=0))) < 0.1)


def test_per_joint_subject_sigma_and_theta_m_deg_centre_the_prior():
    rng = np.random.default_rng(5)
    z = _posture_far_from_theta_m(rng)
    # μ's prior per leg joint: tight on all but hip flexion (both legs alike).
    sigma_mu_deg = np.array([10.0, 0.01, 0.01, 0.01, 0.01, 0.01])
    config = _hierarchical(list(sigma_mu_deg))
    centre_deg = np.rad2deg(THETA_M[LEG]) + 2.0
    config_centred = MeanAngleConfig(**{**config.__dict__, "theta_m_deg": list(centre_deg)})
    for cfg, centre in ((config, THETA_M[LEG]), (config_centred, np.deg2rad(centre_deg))):
        solution, _ = _solve(MeanAngleFamily(cfg, node_rate_hz=60.0), z)
        mu = solution.atVector(keys.U(0))
        sigma_mu = np.deg2rad(np.tile(sigma_mu_deg, 2))
        sigma_c = np.deg2rad(5.0)
        precision = 1.0 / sigma_mu**2 + N_NODES / (SIGMA_Z**2 + sigma_c**2)
        expected = (centre / sigma_mu**2 + z[:, LEG].sum(axis=0) / (SIGMA_Z**2 + sigma_c**2)) / precision
        np.testing.assert_allclose(mu, expected, atol=1e-9)
        np.testing.assert_allclose(
            mu[[1, 2, 3, 4, 5, 7, 8, 9, 10, 11]], centre[[1, 2, 3, 4, 5, 7, 8, 9, 10, 11]], atol=1e-4
        )


def test_mean_angle_config_refuses_a_wrong_centre_or_subject_sigma():
    with pytest.raises(ConfigError, match="theta_m_deg must be empty"):
        MeanAngleConfig(theta_m_deg=[10.0] * 6)
    with pytest.raises(ConfigError, match="subject_sigma_deg must be one angle or 6"):
        MeanAngleConfig(subject_sigma_deg=[5.0, 5.0])
    with pytest.raises(ConfigError, match="subject_sigma_deg"):
        MeanAngleConfig(subject_sigma_deg=0.0)
    with pytest.raises(ConfigError, match="subject_mean"):
        MeanAngleConfig(subject_mean="yes")


def test_batch_and_fixed_lag_estimate_the_subject_mean_hip_flexion_of_a_simulated_walk():
    """A simulated walk whose mean hip flexion is not θ_M's: μ moves towards it, alike offline and online.

    Online, μ is re-stamped by every node's c1 and so never leaves the fixed-lag window:
    after 3 s through a 1 s lag it holds what the whole stream said about the mean posture.
    """
    from gaitsam.conventions import COORDINATE_INDEX
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.sim import simulate_session

    session = simulate_session("ideal", duration=3.0, seed=1)
    overrides = {"mean_angle.subject_mean": True, "mean_angle.subject_sigma_deg": [10.0, 0.5, 0.5, 0.5, 0.5, 0.5]}
    batch = make_estimator("batch", overrides={**overrides, "batch.workers": 1})
    batch.estimate(session.input())
    fixed_lag = make_estimator("fixed-lag", overrides=overrides)
    fixed_lag.estimate(session.input())
    mu_batch = np.deg2rad(batch.windows_[0]["subject_mean_deg"])
    mu_online = fixed_lag.stream_._estimate_of(keys.U(0))
    for side, row in (("r", 0), ("l", 6)):
        truth = np.mean(session.truth.q[:, COORDINATE_INDEX[f"hip_flexion_{side}"]])
        theta_m = THETA_M[6 + row]
        assert abs(truth - theta_m) > np.deg2rad(3.0)  # the test means something
        for mu in (mu_batch, mu_online):
            assert abs(mu[row] - truth) < 0.5 * abs(theta_m - truth)
        assert abs(mu_batch[row] - mu_online[row]) < np.deg2rad(1.5)


def test_stance_chain_prior_holds_mu_along_the_chain_only():
    """``subject_chain_sigma_deg``: prior information diag(1/σ_μ²) + w wᵀ/σ_w² per leg, w = STANCE_CHAIN."""
    from gaitsam.factors.priors import STANCE_CHAIN

    rng = np.random.default_rng(6)
    z = _posture_far_from_theta_m(rng)
    config = _hierarchical(10.0, 0.5)
    solution, _ = _solve(MeanAngleFamily(config, node_rate_hz=60.0), z)
    mu = solution.atVector(keys.U(0))
    sigma_c, sigma_mu, sigma_w = np.deg2rad(5.0), np.deg2rad(10.0), np.deg2rad(0.5)
    data = N_NODES / (SIGMA_Z**2 + sigma_c**2) * np.eye(6)
    prior = np.eye(6) / sigma_mu**2 + np.outer(STANCE_CHAIN, STANCE_CHAIN) / sigma_w**2
    z_mean = z[:, LEG].mean(axis=0)
    for leg in (slice(0, 6), slice(6, 12)):
        theta = THETA_M[LEG][leg]
        expected = np.linalg.solve(prior + data, prior @ theta + data @ z_mean[leg])
        np.testing.assert_allclose(mu[leg], expected, atol=1e-9)
        # μ − θ_M = (Λ₀ + D)⁻¹ D (z̄ − θ_M): along the chain shrunk by d/(d + a + b) (here 0.23),
        # across it by d/(d + a) (0.99), with d = n/(σ_z² + σ_c²), a = 1/σ_μ², b = 1/σ_w².
        d, a, b = data[0, 0], 1.0 / sigma_mu**2, 1.0 / sigma_w**2
        offset, data_offset = mu[leg] - theta, z_mean[leg] - theta
        along, data_along = STANCE_CHAIN @ offset, STANCE_CHAIN @ data_offset
        np.testing.assert_allclose(along, d / (d + a + b) * data_along, atol=1e-9)
        np.testing.assert_allclose(
            offset - along * STANCE_CHAIN, d / (d + a) * (data_offset - data_along * STANCE_CHAIN), atol=1e-9
        )
        assert abs(along) < 0.3 * abs(data_along)
