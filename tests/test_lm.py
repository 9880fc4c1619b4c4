"""The batch solver's Levenberg–Marquardt loop and the batch forms of its Python residuals."""

import gtsam
import numpy as np
from gaitsam.factors import adapter, keys
from gaitsam.factors.priors import KNEE_INDICES, KneeLimitBatch, KneeLimitResidual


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
