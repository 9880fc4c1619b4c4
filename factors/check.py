"""Numerical derivatives of any GTSAM nonlinear factor, for the factor tests.

Central differences on the manifold: each key is perturbed by ``±ε`` along each
tangent direction through ``Values.retract``, the convention of GTSAM's own
``numericalDerivative`` (right perturbations for Pose3).  The analytic Jacobians
come from ``factor.linearize``, which whitens them by the noise model, so both
sides are compared whitened (``factor.whitenedError``).  Use a Gaussian (not a
robust) noise model in such a test: a robust kernel reweights the linearisation.
"""

from __future__ import annotations

import gtsam
import numpy as np


def numerical_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values, eps: float = 1e-6) -> list[np.ndarray]:
    """Central-difference Jacobians of ``factor.whitenedError`` for each of its keys."""
    zero = values.zeroVectors()
    out = []
    for key in factor.keys():
        dim = zero.at(key).size
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            plus, minus = gtsam.VectorValues(), gtsam.VectorValues()
            plus.insert(key, d)
            minus.insert(key, -d)
            e_plus = factor.whitenedError(values.retract(plus))
            e_minus = factor.whitenedError(values.retract(minus))
            cols.append((e_plus - e_minus) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def analytic_jacobians(factor: gtsam.NoiseModelFactor, values: gtsam.Values) -> list[np.ndarray]:
    """The factor's own Jacobians (whitened, as ``linearize`` returns them), one block per key."""
    gaussian = factor.linearize(values)
    A, _ = gaussian.jacobianUnweighted()
    out, col = [], 0
    zero = values.zeroVectors()
    for key in factor.keys():
        dim = zero.at(key).size
        out.append(A[:, col : col + dim])
        col += dim
    return out


def max_jacobian_error(factor: gtsam.NoiseModelFactor, values: gtsam.Values, eps: float = 1e-6) -> float:
    """Largest absolute difference between analytic and numerical Jacobian entries."""
    return max(
        float(np.max(np.abs(a - n)))
        for a, n in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values, eps))
    )
