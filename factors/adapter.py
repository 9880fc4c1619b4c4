"""The one adapter between a factor family and the solvers: Python residuals as GTSAM factors.

A family (:mod:`gaitsam.factors`) hands the solvers a :class:`Bundle`: built-in C++
factors (``ImuFactor``, ``PriorFactorPose3``, linear priors as
``LinearContainerFactor``), which every solver adds as they are, and Python
:class:`Residual`\\ s: keys, a GTSAM noise model and an error function with its
Jacobians, written once.  How a residual becomes a GTSAM factor is the solver's
choice, made here:

- :func:`custom_factor`: a ``gtsam.CustomFactor`` (GTSAM calls Python at every
  linearisation);
- :func:`batch`: all residuals of one kind linearised together by Python on a
  ``Values`` Python owns, into whitened ``JacobianFactor``\\ s
  (:class:`ResidualBatch`; a residual class may provide a vectorised form, as the
  kinematic link does);
- :func:`linear_container_factors`: the same linearisation frozen at a point, as
  ``LinearContainerFactor``\\ s that iSAM2 and the fixed-lag smoother run without
  Python; an online solver re-linearises and swaps them when the point moves.

Why not always ``CustomFactor``: called from inside a C++ optimiser or iSAM2, a
``CustomFactor`` receives a copy of the whole ``Values`` (pybind11 copies what
Python does not own), so its cost grows with the problem: measured here with
gtsam 4.3, 255 µs per call at 1000 variables and 1160 µs at 4000, against 5–6 µs
from a Python-owned ``Values`` (``scripts/bench_batch_speed.py --optimizer-trap``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from . import keys


class Residual:
    """A factor written in Python: keys, noise model, and ``evaluate``.

    Subclasses implement :meth:`evaluate`; the Jacobian blocks are in key order,
    each (rows × the key's tangent dimension), right perturbations for poses.
    Residuals of one class may be linearised together: a class that can do it
    faster than one call per residual overrides :meth:`batch`.

    Parameters
    ----------
    keys : sequence of int
    noise : gtsam.noiseModel.Base
        Gaussian (diagonal or full) or robust.
    """

    __slots__ = ("keys", "noise")

    linear_in: str = ""
    """Key letters (:mod:`keys`) in which the residual is linear: held at fixed values of
    its other variables, it is then a linear factor (:func:`restrict`)."""

    def __init__(self, keys: Sequence[int], noise: gtsam.noiseModel.Base) -> None:
        self.keys = [int(k) for k in keys]
        self.noise = noise

    def evaluate(self, values: gtsam.Values, jacobians: bool = False) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """``(error, [H_key, ...] or None)`` at ``values``."""
        raise NotImplementedError

    @classmethod
    def batch(cls, residuals: Sequence[Residual]) -> ResidualBatch:
        """The residuals (all of this class) as one batch-linearised form."""
        return GenericBatch(residuals)


# ============================================================================ whitening
def whiten(noise: gtsam.noiseModel.Base, error: np.ndarray, H: Sequence[np.ndarray]) -> tuple[list, np.ndarray]:
    """Whitened Jacobian blocks and right-hand side ``b = −whitened error``, as GTSAM linearises.

    A robust model whitens with its Gaussian and then reweights both by
    ``√w(‖whitened error‖)`` (GTSAM's ``Robust::WhitenSystem``).
    """
    base, kernel = (noise.noise(), noise.robust()) if isinstance(noise, gtsam.noiseModel.Robust) else (noise, None)
    e = base.whiten(np.asarray(error, dtype=float))
    A = [base.Whiten(np.asarray(h, dtype=float)) for h in H]
    if kernel is not None:
        w = np.sqrt(kernel.weight(float(np.linalg.norm(e))))
        e = w * e
        A = [w * a for a in A]
    return A, -e


def jacobian_factor(keys: Sequence[int], A: Sequence[np.ndarray], b: np.ndarray) -> gtsam.JacobianFactor:
    """A unit-noise ``JacobianFactor`` from whitened blocks, for any number of keys.

    The Python constructor takes at most three keys; more go through a
    ``GaussianConditional`` with the same rows.
    """
    b = np.asarray(b, dtype=float)
    unit = gtsam.noiseModel.Unit.Create(b.size)
    n = len(keys)
    if n == 1:
        return gtsam.JacobianFactor(keys[0], A[0], b, unit)
    if n == 2:
        return gtsam.JacobianFactor(keys[0], A[0], keys[1], A[1], b, unit)
    if n == 3:
        return gtsam.JacobianFactor(keys[0], A[0], keys[1], A[1], keys[2], A[2], b, unit)
    conditional = gtsam.GaussianConditional(list(zip(keys, A)), 1, b, unit)
    return gtsam.JacobianFactor(conditional)


def linearize(residual: Residual, values: gtsam.Values) -> gtsam.JacobianFactor:
    """One residual linearised at ``values`` (whitened, unit noise)."""
    e, H = residual.evaluate(values, True)
    A, b = whiten(residual.noise, e, H)
    return jacobian_factor(residual.keys, A, b)


def error(residual: Residual, values: gtsam.Values) -> float:
    """GTSAM's factor error: ``½ ‖whitened error‖²``, or the robust loss of it."""
    e, _ = residual.evaluate(values, False)
    return float(residual.noise.loss(residual.noise.squaredMahalanobisDistance(e)))


# ============================================================================ three forms
def custom_factor(residual: Residual) -> gtsam.CustomFactor:
    """The residual as a ``gtsam.CustomFactor`` (signature ``f(this, values, H)``)."""

    def error_function(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        e, jac = residual.evaluate(values, H is not None)
        if H is not None:
            for i, block in enumerate(jac):
                H[i] = block
        return e

    return gtsam.CustomFactor(residual.noise, residual.keys, error_function)


class ResidualBatch:
    """Residuals linearised by Python, outside GTSAM: the batch solver's form.

    Attributes
    ----------
    residuals : list of Residual
    """

    def __init__(self, residuals: Sequence[Residual]) -> None:
        self.residuals = list(residuals)

    def __len__(self) -> int:
        return len(self.residuals)

    def error(self, values: gtsam.Values) -> float:
        """``Σ`` of the residuals' factor errors at ``values``."""
        raise NotImplementedError

    def jacobian_factors(self, values: gtsam.Values) -> list[list[gtsam.JacobianFactor]]:
        """Per residual, its linearisation at ``values`` (one or more whitened factors)."""
        raise NotImplementedError

    def linearize(self, values: gtsam.Values, out: gtsam.GaussianFactorGraph) -> None:
        """Append every residual's linearisation at ``values`` to ``out``."""
        for factors in self.jacobian_factors(values):
            for f in factors:
                out.push_back(f)


class GenericBatch(ResidualBatch):
    """One :meth:`Residual.evaluate` call per residual (families without a vectorised form)."""

    def error(self, values: gtsam.Values) -> float:
        return float(sum(error(r, values) for r in self.residuals))

    def jacobian_factors(self, values: gtsam.Values) -> list[list[gtsam.JacobianFactor]]:
        return [[linearize(r, values)] for r in self.residuals]


def batch(residuals: Sequence[Residual]) -> list[ResidualBatch]:
    """Residuals grouped by class, each group in its class's batch form."""
    groups: dict[type, list[Residual]] = {}
    for r in residuals:
        groups.setdefault(type(r), []).append(r)
    return [cls.batch(group) for cls, group in groups.items()]


def linear_container_factors(batch_form: ResidualBatch, values: gtsam.Values) -> list[list]:
    """Per residual of ``batch_form``, its linearisation at ``values`` frozen as ``LinearContainerFactor``\\ s.

    GTSAM shifts a container's right-hand side itself when the solver moves its
    variables (first order about the point kept here); the caller swaps them for
    fresh ones when the point has moved too far (:mod:`gaitsam.estimators.incremental`).
    """
    out = []
    for residual, factors in zip(batch_form.residuals, batch_form.jacobian_factors(values)):
        point = keys.subset(values, residual.keys)
        out.append([gtsam.LinearContainerFactor(f, point) for f in factors])
    return out


class Restricted(Residual):
    """A residual with some of its variables held at fixed values: a residual of the others.

    Block-coordinate solvers alternate between groups of variables; the factors that
    join two groups enter each group's solve restricted to it.
    """

    __slots__ = ("_fixed", "_free", "_inner")

    def __init__(self, residual: Residual, fixed: gtsam.Values) -> None:
        free = [i for i, key in enumerate(residual.keys) if not fixed.exists(key)]
        super().__init__([residual.keys[i] for i in free], residual.noise)
        self._inner = residual
        self._fixed = fixed
        self._free = free

    def evaluate(self, values, jacobians=False):
        merged = gtsam.Values(self._fixed)
        for key in self.keys:
            merged.insert(key, keys.value(values, key))
        e, H = self._inner.evaluate(merged, jacobians)
        return e, None if H is None else [H[i] for i in self._free]


def restrict(residual: Residual, values: gtsam.Values, free) -> Residual | gtsam.LinearContainerFactor:
    """``residual`` with every variable not in ``free`` held at its value in ``values``.

    Where the residual is linear in the variables left free (:attr:`Residual.linear_in`),
    the answer is its exact linearisation, a built-in linear factor: no Python remains
    in the solve.
    """
    fixed_keys = [key for key in residual.keys if key not in free]
    restricted = Restricted(residual, keys.subset(values, fixed_keys))
    letters = {chr(gtsam.Symbol(key).chr()) for key in restricted.keys}
    if letters <= set(residual.linear_in):
        return gtsam.LinearContainerFactor(linearize(restricted, values), keys.subset(values, restricted.keys))
    return restricted


@dataclass
class Bundle:
    """What a family contributes at one place of the problem (a node, a transition, an anchor).

    Attributes
    ----------
    factors : list of gtsam.NonlinearFactor
        Built-in C++ (or linear) factors: every solver adds them as they are.
    residuals : list of Residual
        Python residuals: each solver turns them into its form (:func:`batch`,
        :func:`custom_factor`, :func:`linear_container_factors`).
    """

    factors: list = field(default_factory=list)
    residuals: list = field(default_factory=list)

    def extend(self, other: Bundle) -> Bundle:
        self.factors.extend(other.factors)
        self.residuals.extend(other.residuals)
        return self

    def __len__(self) -> int:
        return len(self.factors) + len(self.residuals)
