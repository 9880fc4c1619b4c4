"""Levenberg–Marquardt on a ``Values`` Python owns: the batch smoother's optimiser.

GTSAM's own ``LevenbergMarquardtOptimizer`` would hand every Python factor a copy of
the whole ``Values`` at every call (pybind11 copies what Python does not own): 255 µs
per call at 1000 variables and 1160 µs at 4000 with gtsam 4.3, so a 60 s trial
(29 000 variables, 11 000 kinematic links) would spend minutes per iteration.
Measured against this loop on the same windows (``scripts/bench_batch_speed.py
--optimizer-trap``, ``bench_batch_speed_optimizer.json``): the same final error, at
2.4× the CPU for a 1 s window and 16× for 8 s (19.5 s against 1.2 s); its cost per
iteration grows with the window squared, about 80 s for a 32 s window against 1.3 s.  Driven from Python, each
iteration linearises the C++ factors with ``graph.linearize`` and the Python
residuals in their batch form, solves the damped system, retracts, and adjusts λ.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from gaitsam.factors.adapter import ResidualBatch


@dataclass
class LevenbergMarquardtReport:
    """What one LM solve did."""

    iterations: int = 0
    initial_error: float = 0.0
    final_error: float = 0.0
    lambda_final: float = 0.0
    converged: bool = False
    linearize_s: float = 0.0
    solve_s: float = 0.0
    linearize_cpu_s: float = 0.0
    solve_cpu_s: float = 0.0


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    *,
    max_iterations: int = 30,
    lambda_initial: float = 1e-3,
    lambda_max: float = 1e6,
    relative_tolerance: float = 1e-5,
    batches: Sequence[ResidualBatch] = (),
) -> tuple[gtsam.Values, gtsam.GaussianFactorGraph, LevenbergMarquardtReport]:
    """Levenberg–Marquardt on a Python-owned ``Values`` (docs/engineering-notes.md).

    Each iteration linearises once; trial steps solve the linearised graph plus
    ``√λ·I`` damping rows on every variable, accepted when the nonlinear error
    drops (λ ÷ 10) and retried with λ × 10 otherwise.  The COLAMD ordering is
    computed once, and the damping rows once per value of λ.

    ``batches`` (:class:`gaitsam.factors.adapter.ResidualBatch`) hold the Python
    residuals, kept outside ``graph`` and linearised by Python on the ``Values`` it
    owns: their error is added to the graph's and their Jacobian factors to every
    linearisation.

    Returns the solution, the undamped linearisation at it (for marginals) and a
    report.
    """
    report = LevenbergMarquardtReport()

    def total_error(x: gtsam.Values) -> float:
        return graph.error(x) + sum(b.error(x) for b in batches)

    def linearize(x: gtsam.Values) -> gtsam.GaussianFactorGraph:
        t, c = time.perf_counter(), time.process_time()
        out = graph.linearize(x)
        for b in batches:
            b.linearize(x, out)
        report.linearize_s += time.perf_counter() - t
        report.linearize_cpu_s += time.process_time() - c
        return out

    error = total_error(values)
    report.initial_error = error
    zero = values.zeroVectors()
    key_dims = [(key, zero.at(key).size) for key in values.keys()]
    damping_rows: dict[float, gtsam.GaussianFactorGraph] = {}

    unit_noise = {dim: gtsam.noiseModel.Unit.Create(dim) for dim in {d for _, d in key_dims}}

    def damping(lam: float) -> gtsam.GaussianFactorGraph:
        if lam not in damping_rows:
            rows = gtsam.GaussianFactorGraph()
            # One matrix per dimension, shared by every key of it (the factors copy it).
            blocks = {dim: (np.sqrt(lam) * np.eye(dim), np.zeros(dim), noise) for dim, noise in unit_noise.items()}
            for key, dim in key_dims:
                rows.add(key, *blocks[dim])
            damping_rows[lam] = rows
        return damping_rows[lam]

    lam = lambda_initial
    linear = linearize(values)
    ordering = gtsam.Ordering.ColamdGaussianFactorGraph(linear)
    for iteration in range(max_iterations):
        report.iterations = iteration + 1
        improved = False
        while lam <= lambda_max:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            damped.push_back(damping(lam))
            t, c = time.perf_counter(), time.process_time()
            try:
                delta = damped.optimize(ordering)
            except RuntimeError as e:
                # Too poorly conditioned for this λ (a direction only the priors hold, as
                # the heading and position of a trial without markers): damp more.
                if "Indeterminate" not in str(e):
                    raise
                lam *= 100.0
                continue
            finally:
                report.solve_s += time.perf_counter() - t
                report.solve_cpu_s += time.process_time() - c
            # A rejected step is first shortened (a cheap error evaluation) before λ
            # grows (a new solve): robust kernels and flips make full steps overshoot.
            for step in (1.0, 0.5, 0.25):
                candidate = values.retract(delta if step == 1.0 else delta.scale(step))
                new_error = total_error(candidate)
                if np.isfinite(new_error) and new_error < error:
                    break
            if np.isfinite(new_error) and new_error < error:
                decrease = (error - new_error) / max(error, 1e-300)
                values, error = candidate, new_error
                lam = max(lam / 10.0, 1e-12) if step == 1.0 else lam
                improved = True
                break
            lam *= 100.0
        if not improved:
            report.converged = True
            break
        linear = linearize(values)
        if decrease < relative_tolerance:
            report.converged = True
            break
    report.final_error = error
    report.lambda_final = lam
    return values, linear, report
