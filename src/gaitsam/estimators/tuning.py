"""EKF-CA tuning (paper Eq. 9): bounded derivative-free search of the 13 parameters.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.D: find
``V = [Q_θ, Q_θ̇, Q_θ̈, R_p, R_q, R_a, R_Ω, R_θ(6)]`` minimising the squared
difference between the estimated and reference joint coordinates over a trial,
subject to ``V⁻ ≤ V ≤ V⁺``.  The paper used IPOPT's local derivative-free solver
and needed more than 10 h.

Here:

- The search is a **parallel compass (pattern) search** in log10(V) (Kolda, Lewis &
  Torczon, SIAM Review 45:385, 2003): from the incumbent, poll ±step along each of
  the 13 axes (26 candidates, evaluated concurrently; ``free`` restricts the axes), move to the best poll that
  improves, otherwise halve the step.  Parameters are variances spanning orders of
  magnitude, so the search works on their logarithm; bounds clip the polls.
- **Early stopping, per candidate:** the cost is a sum of non-negative terms
  accumulated as the filter runs, so a candidate whose partial cost already exceeds
  the incumbent's is stopped at once (it cannot win).  A diverging filter stops too.
- **Early stopping, per search:** the search ends when the step falls below
  ``min_step_log10``, after ``max_evaluations`` runs, after ``max_seconds``, or when
  ``patience`` iterations in a row improve the cost by less than ``rel_tol``.
- Candidates run through any :class:`concurrent.futures.Executor` (a process pool by
  default; a Dask ``client.get_executor()`` fits the same slot).

The cost (Eq. 9) is ``Σ_k Σ_j (θ_ref,j(t_k) − θ_j(t_k))²`` over the filter's output
times t_k (reference linearly interpolated), in SI units, all 18 coordinates.
Estimators never see the truth: the reference is handed to the cost, not the filter.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np

from gaitsam.conventions import N_DOF
from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCa, EkfCaConfig
from gaitsam.session import Session


@dataclass
class CandidateResult:
    """One filter run of the search."""

    vector: np.ndarray
    cost: float
    complete: bool  # False when stopped early (pruned or diverged)
    diverged: bool
    seconds: float


class _ReferenceCost:
    """Running Eq. 9 cost of a filter run against a reference trajectory; stops when above a threshold."""

    def __init__(self, t_ref: np.ndarray, q_ref: np.ndarray, abort_above: float) -> None:
        self.t_ref = np.asarray(t_ref, dtype=float)
        self.q_ref = np.asarray(q_ref, dtype=float)
        self.abort_above = abort_above
        self.cost = 0.0
        self.n = 0

    def __call__(self, t: float, q: np.ndarray) -> bool:
        if t < self.t_ref[0] or t > self.t_ref[-1]:
            return False
        k = int(np.searchsorted(self.t_ref, t))
        k = min(max(k, 1), self.t_ref.size - 1)
        t0, t1 = self.t_ref[k - 1], self.t_ref[k]
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        ref = (1.0 - w) * self.q_ref[k - 1] + w * self.q_ref[k]
        self.cost += float(np.sum((ref - q) ** 2))
        self.n += 1
        return self.cost > self.abort_above


def evaluate_candidate(
    base: dict, vector: np.ndarray, trials: list[tuple[Session, np.ndarray, np.ndarray]], abort_above: float
) -> CandidateResult:
    """Eq. 9 cost of the EKF-CA with tuning vector ``vector`` over ``trials``.

    Module-level (picklable) so that process pools and Dask can run it.  Stops as soon
    as the accumulated cost exceeds ``abort_above``.
    """
    wall = time.perf_counter()
    config = EkfCaConfig(**base).with_vector(np.asarray(vector, dtype=float))
    est = EkfCa(config)
    total, complete, diverged = 0.0, True, False
    for session, t_ref, q_ref in trials:
        monitor = _ReferenceCost(t_ref, q_ref, abort_above - total)
        traj = est.estimate(session, monitor=monitor)
        total += monitor.cost
        if traj.diagnostics["diverged"]:
            return CandidateResult(np.asarray(vector), math.inf, False, True, time.perf_counter() - wall)
        if traj.diagnostics["stopped_early"]:
            complete = False
            break
    return CandidateResult(np.asarray(vector), total, complete, diverged, time.perf_counter() - wall)


@dataclass
class TuningSettings:
    """Bounds and stopping rules of the search (all in the units of V, variances)."""

    start: np.ndarray = field(default_factory=lambda: V_OPT.copy())
    lower: np.ndarray = field(default_factory=lambda: V_OPT * 1e-3)
    upper: np.ndarray = field(default_factory=lambda: V_OPT * 1e3)
    initial_step_log10: float = 1.0
    min_step_log10: float = 0.1
    max_evaluations: int = 400
    max_seconds: float | None = None
    patience: int = 4
    rel_tol: float = 1e-3
    free: tuple[str, ...] | None = None  # names (V_NAMES) to tune; None = all 13

    def __post_init__(self) -> None:
        if self.free is not None:
            unknown = sorted(set(self.free) - set(V_NAMES))
            if unknown or not self.free:
                raise ConfigError(f"free must name some of {list(V_NAMES)}; unknown: {unknown}")
            self.free = tuple(self.free)
        for name in ("start", "lower", "upper"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (13,):
                raise ConfigError(f"{name} must have 13 values ({', '.join(V_NAMES)}), got {arr.size}")
            if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ConfigError(f"{name} must be positive variances, got {arr.tolist()}")
            setattr(self, name, arr)
        if np.any(self.lower > self.upper):
            bad = [V_NAMES[i] for i in np.flatnonzero(self.lower > self.upper)]
            raise ConfigError(f"lower bound above upper bound for {bad}")
        self.start = np.clip(self.start, self.lower, self.upper)
        if not (self.initial_step_log10 > 0 and self.min_step_log10 > 0):
            raise ConfigError("initial_step_log10 and min_step_log10 must be positive")


class EkfCaTuner:
    """Solve Eq. 9 for the EKF-CA's 13 parameters.

    Parameters
    ----------
    settings : TuningSettings, optional
        Start (default: the paper's V_opt), bounds (default: V_opt ×/÷ 1000) and stopping rules.
    base_config : EkfCaConfig, optional
        Everything that is not tuned (stepping, occlusion, c2...); ``track_residuals``
        is switched off during the search.
    executor : concurrent.futures.Executor, optional
        Where candidates run; by default a process pool of ``max_workers``.
    max_workers : int
        Size of the default pool.

    Attributes
    ----------
    best_vector_ : (13,) array
    best_cost_ : float
    config_ : EkfCaConfig
        ``base_config`` with the best vector.
    history_ : list of dict
        Every evaluation: vector, cost, complete, diverged, seconds, iteration.
    n_evaluations_, seconds_, stop_reason_ :
        Counters of the search.

    Notes
    -----
    Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Eq. 9; Kolda, Lewis & Torczon,
    "Optimization by direct search", SIAM Review 45:385–482, 2003.
    """

    def __init__(
        self,
        settings: TuningSettings | None = None,
        base_config: EkfCaConfig | None = None,
        executor: Executor | None = None,
        max_workers: int = 2,
    ) -> None:
        self.settings = settings if settings is not None else TuningSettings()
        self.base_config = base_config if base_config is not None else EkfCaConfig()
        self.executor = executor
        self.max_workers = max_workers

    def _base_dict(self) -> dict:
        d = asdict(self.base_config)
        d["track_residuals"] = False
        return d

    def tune(self, trials: list[tuple[Session, np.ndarray, np.ndarray]]) -> EkfCaTuner:
        """Search over ``trials`` = [(session, t_ref, q_ref), ...]; returns self.

        ``q_ref`` is (N, 18) in gaitsam order, SI.  The sessions are passed without their
        truth (estimators never see it).
        """
        if not trials:
            raise ValueError("tune() needs at least one (session, t_ref, q_ref) trial")
        for i, (_, t_ref, q_ref) in enumerate(trials):
            if np.asarray(q_ref).shape != (np.asarray(t_ref).size, N_DOF):
                raise ValueError(f"trial {i}: q_ref must be (len(t_ref), 18), got {np.asarray(q_ref).shape}")
        trials = [
            (
                Session(
                    imu=s.imu,
                    markers=s.markers,
                    subject=s.subject,
                    metadata=s.metadata,
                    cameras=s.cameras,
                    imu_to_camera_offset=s.imu_to_camera_offset,
                ),
                np.asarray(t, dtype=float),
                np.asarray(q, dtype=float),
            )
            for s, t, q in trials
        ]
        st = self.settings
        base = self._base_dict()
        own_pool = self.executor is None
        pool = ProcessPoolExecutor(max_workers=self.max_workers) if own_pool else self.executor
        wall = time.perf_counter()
        self.history_: list[dict] = []
        try:
            x = np.log10(st.start)
            lo, hi = np.log10(st.lower), np.log10(st.upper)
            first = evaluate_candidate(base, 10.0**x, trials, math.inf)
            self._record(first, 0)
            f = first.cost
            step = st.initial_step_log10
            iteration, stale = 0, 0
            self.stop_reason_ = "min_step"
            while step >= st.min_step_log10:
                iteration += 1
                if len(self.history_) >= st.max_evaluations:
                    self.stop_reason_ = "max_evaluations"
                    break
                if st.max_seconds is not None and time.perf_counter() - wall > st.max_seconds:
                    self.stop_reason_ = "max_seconds"
                    break
                polls = []
                axes = range(13) if st.free is None else [V_NAMES.index(n) for n in st.free]
                for i in axes:
                    for sign in (1.0, -1.0):
                        y = x.copy()
                        y[i] = np.clip(y[i] + sign * step, lo[i], hi[i])
                        if not np.allclose(y, x) and not any(np.allclose(y, p) for p in polls):
                            polls.append(y)
                futures = [pool.submit(evaluate_candidate, base, 10.0**y, trials, f) for y in polls]
                results = [fu.result() for fu in futures]
                for r in results:
                    self._record(r, iteration)
                best = min(results, key=lambda r: r.cost) if results else None
                if best is not None and best.complete and best.cost < f:
                    improvement = (f - best.cost) / f if np.isfinite(f) and f > 0 else 1.0
                    x, f = np.log10(best.vector), best.cost
                    stale = stale + 1 if improvement < st.rel_tol else 0
                    if stale >= st.patience:
                        self.stop_reason_ = "no_improvement"
                        break
                else:
                    step *= 0.5
        finally:
            if own_pool:
                pool.shutdown()
        self.best_vector_ = 10.0**x
        self.best_cost_ = f
        self.config_ = self.base_config.with_vector(self.best_vector_)
        self.n_evaluations_ = len(self.history_)
        self.seconds_ = time.perf_counter() - wall
        return self

    def _record(self, r: CandidateResult, iteration: int) -> None:
        self.history_.append(
            {
                "iteration": iteration,
                "vector": r.vector.tolist(),
                "cost": r.cost,
                "complete": r.complete,
                "diverged": r.diverged,
                "seconds": r.seconds,
            }
        )
