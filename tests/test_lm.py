"""The batch solver's Levenberg–Marquardt loop and the batch forms of its Python residuals."""

import gtsam
import numpy as np
from gaitsam.factors import adapter, keys
from gaitsam.factors.priors import KNEE_INDICES, KneeLimitBatch, KneeLimitResidual

from gaitsam.estimators.lm import levenberg_marquardt


def _knee_window(n=40, seed=1):
    rng = np.random.default_rng(seed)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, np.deg2rad(1.0))
    values = gtsam.Values()
    residuals = []
    for k in range(n):
        q = rng.normal(scale=0.05, size=18)
        q[KNEE_INDICES] = rng.normal(scale=0.1, size=2)  # about half the hinges active
        values.insert(keys.Q(k), q)
        residuals.append(KneeLimitResidual(k, 0.0, noise))
    return values, residuals


def _augmented_hessian(graph, n):
    """The normal equations of ``graph`` over q_0..q_n-1 (every key present through a zero-weight row)."""
    full = gtsam.GaussianFactorGraph()
    full.push_back(graph)
    ordering = gtsam.Ordering()
    for k in range(n):
        full.add(keys.Q(k), np.zeros((1, 18)), np.zeros(1), gtsam.noiseModel.Unit.Create(1))
        ordering.push_back(keys.Q(k))
    return full.augmentedHessian(ordering)


def test_knee_limit_batch_is_the_generic_linearisation():
    values, residuals = _knee_window()
    batch = KneeLimitResidual.batch(residuals)
    generic = adapter.GenericBatch(residuals)
    assert isinstance(batch, KneeLimitBatch)
    assert np.isclose(batch.error(values), generic.error(values), rtol=1e-12)
    ours, reference = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
    batch.linearize(values, ours)
    generic.linearize(values, reference)
    # Inactive hinges build no factor, and the normal equations are the same.
    active = sum(np.any(values.atVector(keys.Q(k))[KNEE_INDICES] > 0) for k in range(len(residuals)))
    assert 0 < ours.size() == active < reference.size()
    assert np.allclose(_augmented_hessian(ours, len(residuals)), _augmented_hessian(reference, len(residuals)))


def test_damping_grouped_per_node_gives_the_per_variable_solution():
    """Block-diagonal damping rows per node are the same damping as one row block per variable."""
    rng = np.random.default_rng(3)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    n = 30
    for k in range(n):
        values.insert(keys.Q(k), rng.normal(size=18))
        values.insert(keys.V(k), rng.normal(size=18))
        graph.add(
            gtsam.PriorFactorVector(keys.Q(k), np.sin(k) * np.ones(18), gtsam.noiseModel.Isotropic.Sigma(18, 0.1))
        )
        if k:
            graph.add(
                gtsam.BetweenFactorVector(
                    keys.Q(k - 1), keys.Q(k), np.ones(18), gtsam.noiseModel.Isotropic.Sigma(18, 1)
                )
            )
        graph.add(
            gtsam.BetweenFactorVector(keys.Q(k), keys.V(k), np.zeros(18), gtsam.noiseModel.Isotropic.Sigma(18, 1))
        )
    _, residuals = _knee_window(n)
    batches = adapter.batch(residuals)
    plain, _, plain_report = levenberg_marquardt(graph, values, batches=batches, max_iterations=20)
    grouped, _, grouped_report = levenberg_marquardt(
        graph, values, batches=batches, max_iterations=20, damping_group=keys.node_of
    )
    assert grouped_report.iterations == plain_report.iterations
    assert np.isclose(grouped_report.final_error, plain_report.final_error, rtol=1e-10)
    for k in range(n):
        assert np.allclose(grouped.atVector(keys.Q(k)), plain.atVector(keys.Q(k)), atol=1e-10)
    assert plain_report.final_error < 0.05 * plain_report.initial_error  # it solved something
