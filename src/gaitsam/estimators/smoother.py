"""`BatchSmoother`: the factor graph of a whole trial, solved offline.

The problem (:mod:`gaitsam.estimators.problem`) gives every node's variables and
factor bundles; this module assembles a window of nodes into one graph, solves it
with Levenberg–Marquardt on a ``Values`` Python owns (:mod:`gaitsam.estimators.lm`;
the Python residuals in their batch form), and recovers the marginal covariances of
q from the Bayes tree of the final linearisation (:mod:`gaitsam.estimators.marginals`).
Long trials are solved in overlapping windows, several at once in worker processes
(:mod:`gaitsam.estimators.windows`).

With Fourier periodicity (``fg-fs``) the 162-dimensional coefficients would sit in
every clique of the trajectory's elimination, so the window is solved by
block-coordinate descent over the same factors: the trajectory with the series held
fixed (the Fourier residual is then a linear prior on q and q̇), and the series
(phase and coefficients) with the trajectory held fixed, in turn.

References
----------
Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021.
Dellaert & Kaess, "Factor Graphs for Robot Perception", Found. Trends Robotics, 2017.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gaitsam.conventions import N_DOF
from gaitsam.estimators.base import Estimator
from gaitsam.estimators.config import SmootherConfig
from gaitsam.estimators.initial import filter_start, imu_consistent_velocities
from gaitsam.estimators.lm import levenberg_marquardt
from gaitsam.estimators.marginals import q_marginal_covariances
from gaitsam.estimators.problem import Problem, offline_problem
from gaitsam.estimators.windows import SpilledRows, WindowSolution, resolve_workers, solve_windows, window_layout
from gaitsam.factors import adapter, keys
from gaitsam.progress import Progress
from gaitsam.trajectory import Trajectory


@dataclass
class Window:
    """One window's graph: nodes ``[k0, k1)``, built-in factors, Python residuals, initial values."""

    k0: int
    k1: int
    graph: gtsam.NonlinearFactorGraph
    residuals: list = field(default_factory=list)
    values: gtsam.Values = field(default_factory=gtsam.Values)

    def size(self) -> int:
        return int(self.graph.size()) + len(self.residuals)


def build_window(
    problem: Problem, k0: int, k1: int, q0: np.ndarray, v0: np.ndarray, estimate: gtsam.Values | None = None
) -> Window:
    """The graph of nodes ``[k0, k1)`` from the initial trajectory ``(q0, v0)`` (n, 18).

    With ``estimate`` (a previous solution of the same window), marker flips are
    re-chosen against it (a smoothed estimate is trusted) and it becomes the
    initial values.
    """
    if k1 - k0 < 2:
        raise ValueError(f"a window needs at least 2 nodes, got [{k0}, {k1})")
    values = gtsam.Values()
    for i, k in enumerate(range(k0, k1)):
        for key, value in problem.node_values(k, q0[i], v0[i]).items():
            values.insert(key, value)
    for k in range(k0, k1):
        for key, value in problem.variables(k, values, first=k == k0).items():
            values.insert(key, value)
    source = values if estimate is None else estimate
    problem.marker.trusted = estimate is not None
    window = Window(k0, k1, gtsam.NonlinearFactorGraph())
    imu_factors = {}
    for k, bundle in zip(range(k0, k1), problem.nodes(k0, k1, source)):
        _add(window, bundle)
        if k + 1 < k1:
            transition = problem.transition(k, source)
            _add(window, transition)
            for f in transition.factors:
                if isinstance(f, gtsam.ImuFactor):
                    imu_factors[(keys.unit_of(f.keys()[0]), k)] = f
    if estimate is None and problem.imu is not None:
        imu_consistent_velocities(
            values, problem.imu_units, k0, k1, imu_factors, problem.config.link.velocity_sigma_mps
        )
    _add(window, problem.anchor(k0, values))
    window.values = values if estimate is None else gtsam.Values(estimate)
    return window


def _add(window: Window, bundle: adapter.Bundle) -> None:
    for f in bundle.factors:
        window.graph.add(f)
    window.residuals.extend(bundle.residuals)


def split_window(window: Window, is_series) -> tuple[Window, Window]:
    """The trajectory's and the series' parts of a window, each with the other held fixed.

    A factor on series variables only goes to the series, one on none to the
    trajectory; a Python residual on both enters each restricted to it
    (:func:`gaitsam.factors.adapter.restrict`).
    """
    values = window.values
    all_keys = list(values.keys())
    series_keys = {k for k in all_keys if is_series(k)}
    trajectory = Window(window.k0, window.k1, gtsam.NonlinearFactorGraph())
    series = Window(window.k0, window.k1, gtsam.NonlinearFactorGraph())
    trajectory.values = keys.subset(values, [k for k in all_keys if k not in series_keys])
    series.values = keys.subset(values, [k for k in all_keys if k in series_keys])
    for i in range(window.graph.size()):
        f = window.graph.at(i)
        on_series = [k in series_keys for k in f.keys()]
        if all(on_series):
            series.graph.add(f)
        elif not any(on_series):
            trajectory.graph.add(f)
        else:
            raise ValueError("a built-in factor joins the trajectory and the series; write it as a Python residual")
    for r in window.residuals:
        on_series = [k in series_keys for k in r.keys]
        if all(on_series):
            series.residuals.append(r)
        elif not any(on_series):
            trajectory.residuals.append(r)
        else:
            for part, free in ((series, series_keys), (trajectory, set(r.keys) - series_keys)):
                restricted = adapter.restrict(r, values, free)
                if isinstance(restricted, adapter.Residual):
                    part.residuals.append(restricted)
                else:
                    part.graph.add(restricted)
    return trajectory, series


def solve(window: Window, cfg: SmootherConfig, max_iterations: int):
    """Levenberg–Marquardt on a window: ``(values, linearisation at them, report)``."""
    return levenberg_marquardt(
        window.graph,
        window.values,
        batches=adapter.batch(window.residuals),
        max_iterations=max_iterations,
        lambda_initial=cfg.batch.lambda_initial,
        lambda_max=cfg.batch.lambda_max,
        relative_tolerance=cfg.batch.relative_tolerance,
    )


def trajectory_of(values: gtsam.Values, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
    """q and q̇ (n, 18) of nodes ``[k0, k1)`` in ``values``."""
    q = np.stack([values.atVector(keys.Q(k)) for k in range(k0, k1)])
    v = np.stack([values.atVector(keys.V(k)) for k in range(k0, k1)])
    return q, v


@dataclass
class _Solved:
    """One start's solve of a window."""

    start: str
    values: gtsam.Values
    linear: gtsam.GaussianFactorGraph
    report: object
    window: Window
    iterations: int
    series_iterations: int
    build_s: float
    build_cpu_s: float
    flips_resolved: int


def _solve_from(problem: Problem, k0: int, k1: int, start: str, Q0: np.ndarray, V0: np.ndarray) -> _Solved:
    """The window ``[k0, k1)`` built at ``(Q0, V0)`` and solved: the flip passes and, with Fourier, the series."""
    cfg = problem.config
    flips_before = problem.marker.flips_resolved
    if problem.fourier is not None:
        problem.fourier.fit_guess(k0, Q0, V0)
    t, c = time.perf_counter(), time.process_time()
    window = first = build_window(problem, k0, k1, Q0, V0)
    build_s, build_cpu_s = time.perf_counter() - t, time.process_time() - c
    passes = cfg.marker.flip_passes if cfg.marker.resolve_flips else 1
    if problem.fourier is not None:
        passes = max(passes, cfg.fourier.rounds)
    iterations = series_iterations = 0
    values = window.values
    for p in range(passes):
        if p > 0:
            window = build_window(problem, k0, k1, Q0, V0, estimate=values)
        # Later passes start from a converged solution: a few steps suffice.
        steps = cfg.batch.max_iterations if p == 0 else max(3, cfg.batch.max_iterations // 5)
        if problem.fourier is None:
            values, linear, report = solve(window, cfg, steps)
        else:
            trajectory, series = split_window(window, problem.is_series_key)
            if p > 0:
                # The series for the current trajectory, then the trajectory for it.
                series.values, _, series_report = solve(series, cfg, 10)
                series_iterations += series_report.iterations
                trajectory, _ = split_window(_merged(window, series.values), problem.is_series_key)
            trajectory_values, linear, report = solve(trajectory, cfg, steps)
            values = gtsam.Values(trajectory_values)
            values.insert(series.values)
        iterations += report.iterations
    flips = problem.marker.flips_resolved - flips_before
    return _Solved(start, values, linear, report, first, iterations, series_iterations, build_s, build_cpu_s, flips)


def solve_window(problem: Problem, k0: int, k1: int, keep0: int, keep1: int) -> WindowSolution:
    """Build, solve and (optionally) marginalise the window ``[k0, k1)``; keep ``[keep0, keep1)``.

    The window initialises itself (inverse geometry from its first seen node, or the
    filter's trajectory), so windows are independent and may be solved in any order or
    at once.  Where the start offers two (a doubtful filter start,
    :meth:`gaitsam.estimators.initial.FilterStart.starts`), both are solved and the
    lower final cost is kept.
    """
    cfg = problem.config
    flips_before = problem.marker.flips_resolved
    t_window, c_window = time.perf_counter(), time.process_time()
    times = np.asarray([problem.times[k] for k in range(k0, k1)])
    tried = [_solve_from(problem, k0, k1, *start) for start in problem.initial.starts(times, k0, k1)]
    best = min(tried, key=lambda solved: solved.report.final_error)
    problem.marker.flips_resolved = flips_before + best.flips_resolved  # the kept solve's flips only
    values, linear, report, window = best.values, best.linear, best.report, best.window
    iterations, series_iterations = best.iterations, best.series_iterations
    build_s, build_cpu_s = sum(x.build_s for x in tried), sum(x.build_cpu_s for x in tried)
    t_solved, c_solved = time.perf_counter(), time.process_time()
    q, v = trajectory_of(values, keep0, keep1)
    q_cov = None
    covariance_note = None
    if cfg.batch.compute_covariance:
        try:
            q_cov = q_marginal_covariances(linear, k0, k1)[keep0 - k0 : keep1 - k0]
        except RuntimeError as e:
            if "Indeterminate" not in str(e):
                raise
            # Some direction is held by no factor but the damping (no marker in the window).
            q_cov = np.full((keep1 - keep0, N_DOF, N_DOF), np.nan)
            covariance_note = "marginals not computed: the window's information matrix is singular"
    t_end, c_end = time.perf_counter(), time.process_time()
    diagnostics = {
        "k0": k0,
        "k1": k1,
        "iterations": iterations,
        "series_iterations": series_iterations,
        "initial_error": report.initial_error,
        "final_error": report.final_error,
        "converged": report.converged,
        "build_s": build_s,
        "solve_s": t_solved - t_window - build_s,
        "linearize_s": report.linearize_s,
        "sparse_solve_s": report.solve_s,
        "covariance_s": t_end - t_solved,
        # CPU seconds of the process that solved the window (the machine is shared: wall time is noisy).
        "build_cpu_s": build_cpu_s,
        "solve_cpu_s": c_solved - c_window - build_cpu_s,
        "linearize_cpu_s": report.linearize_cpu_s,
        "sparse_solve_cpu_s": report.solve_cpu_s,
        "covariance_cpu_s": c_end - c_solved,
        "factors": window.size(),
        "variables": int(window.values.size()),
        "pid": os.getpid(),
    }
    if covariance_note is not None:
        diagnostics["covariance_note"] = covariance_note
    if values.exists(keys.U(0)):  # c1 towards the subject's mean posture: its estimate in this window
        diagnostics["subject_mean_deg"] = np.rad2deg(values.atVector(keys.U(0))).tolist()
    # The window started from inverse geometry although a filter start was asked for (FilterStart).
    for f0, f1, why in getattr(problem.initial, "fallback_windows", []):
        if (f0, f1) == (k0, k1):
            diagnostics["start_fallback"] = f"nodes [{k0}, {k1}): {why}; started from inverse geometry"
    if len(tried) > 1:
        for f0, f1, why in getattr(problem.initial, "doubtful_windows", []):
            if (f0, f1) == (k0, k1):
                diagnostics["start_doubt"] = why
        diagnostics["start_tried"] = {x.start: float(x.report.final_error) for x in tried}
        diagnostics["start_chosen"] = best.start
    return WindowSolution(
        keep0=keep0,
        keep1=keep1,
        q=q,
        v=v,
        q_cov=q_cov,
        diagnostics=diagnostics,
        flips_resolved=problem.marker.flips_resolved - flips_before,
        cpu_s=c_end - c_window,
    )


def _merged(window: Window, series_values: gtsam.Values) -> Window:
    """``window`` with its series variables replaced by ``series_values``."""
    values = gtsam.Values(window.values)
    values.update(series_values)
    return Window(window.k0, window.k1, window.graph, window.residuals, values)


class BatchSmoother(Estimator):
    """Offline factor-graph smoother of a whole trial (Levenberg–Marquardt).

    Parameters
    ----------
    config : SmootherConfig, optional

    Attributes
    ----------
    windows_ : list of dict
        Per window: node range, LM report, timings (CPU seconds of the process that
        solved it), the solving process id.
    problem_ : Problem
        The problem of the last session (flip counts, families).
    nodes_ : NodeTable
        Its nodes.

    Notes
    -----
    The factor graph of :mod:`gaitsam.estimators.problem`; the paper's EKF models
    (Mallat et al. 2021, Eq. 3–7) become its motion prior and Fourier factors.
    """

    name = "batch"

    def __init__(self, config: SmootherConfig | None = None) -> None:
        self.config = config if config is not None else SmootherConfig()

    def online(self, session):
        """The same problem online: the fixed-lag smoother of this config (``--follow``)."""
        from gaitsam.estimators.incremental import FixedLagSmoother

        return FixedLagSmoother(self.config).online(session)

    def estimate(self, session) -> Trajectory:
        """Smooth ``session`` (a truth-free :class:`~gaitsam.session.SessionInput`) into a :class:`Trajectory`."""
        cfg = self.config
        t_start, c_start = time.perf_counter(), time.process_time()
        problem, data = offline_problem(session, cfg)
        start_info: dict = {"start": cfg.batch.start}
        if cfg.batch.start != "inverse-geometry":
            # Three marker sigmas at the 90th percentile: on paper2021 a good filter start sits at
            # one (2.8-3.1 deg), on the hard preset every window at 15-23 deg.
            doubtful = 3.0 * cfg.marker.rotation_sigma_deg
            problem.initial, start_info = filter_start(session, cfg.batch.start, problem.initial, doubtful)
        self.problem_, self.nodes_ = problem, data.nodes
        nodes = data.nodes
        n = len(nodes)
        workers = resolve_workers(cfg.batch.workers)
        spans = window_layout(
            nodes.t, cfg.batch.window_s, cfg.batch.window_overlap_s, workers, cfg.batch.min_parallel_window_s
        )
        q = np.empty((n, N_DOF))
        v = np.empty((n, N_DOF))
        # On disk while the workers solve (93 MB for 10 minutes), in memory once they are gone.
        covariances = SpilledRows(n, (N_DOF, N_DOF)) if cfg.batch.compute_covariance else None

        progress = Progress(
            f"{self.name or 'batch'}: windows solved",
            total=len(spans),
            stream=self.progress_stream,
            enabled=self.progress_stream is not None,
        )

        def place(sol: WindowSolution) -> None:
            progress.set(min(progress.done + 1, len(spans)), detail=f"{sol.diagnostics['iterations']} LM iterations")
            q[sol.keep0 : sol.keep1] = sol.q
            v[sol.keep0 : sol.keep1] = sol.v
            if covariances is not None:
                covariances.write(sol.keep0, sol.q_cov)
            sol.q_cov = None  # placed: not held a second time while the other windows arrive

        solutions, processes = solve_windows(solve_window, problem, spans, workers, place)
        progress.close()
        q_cov = covariances.read() if covariances is not None else None
        self.windows_ = [sol.diagnostics for sol in solutions]
        flips = problem.marker.flips_resolved + (sum(s.flips_resolved for s in solutions) if processes > 1 else 0)
        wall = time.perf_counter() - t_start
        # CPU of this process plus that of the workers' window solves.
        cpu = time.process_time() - c_start + (sum(sol.cpu_s for sol in solutions) if processes > 1 else 0.0)
        diagnostics = {
            "wall_time_s": wall,
            "cpu_time_s": cpu,
            "frames_per_s": n / wall if wall > 0 else float("nan"),
            "windows": len(spans),
            "workers": processes,
            "iterations": int(sum(w["iterations"] for w in self.windows_)),
            "converged": bool(all(w["converged"] for w in self.windows_)),
            "final_error": float(sum(w["final_error"] for w in self.windows_)),
            "flips_resolved": int(flips),
            "nodes": n,
            **start_info,
        }
        fallback = [sol.diagnostics["start_fallback"] for sol in solutions if "start_fallback" in sol.diagnostics]
        if fallback:
            diagnostics["start_fallback"] = fallback
        both = [sol.diagnostics for sol in solutions if "start_chosen" in sol.diagnostics]
        if both:
            # Windows solved from both starts (a doubtful filter start): which one each kept.
            diagnostics["start_chosen"] = [
                f"nodes [{w['k0']}, {w['k1']}): {w['start_doubt']}; kept {w['start_chosen']} "
                + "(final cost "
                + ", ".join(f"{name} {cost:.0f}" for name, cost in w["start_tried"].items())
                + ")"
                for w in both
            ]
        return Trajectory(t=nodes.t.copy(), q=q, v=v, q_cov=q_cov, method=self.name or "batch", diagnostics=diagnostics)
