"""EKF-CA tuning (paper Eq. 9): a derivative-free search of the 13 parameters that converges.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.D: find
``V = [Q_θ, Q_θ̇, Q_θ̈, R_p, R_q, R_a, R_Ω, R_θ(6)]`` minimising the squared
difference between the estimated and reference joint coordinates, subject to
``V⁻ ≤ V ≤ V⁺``.  The paper used IPOPT's local derivative-free solver on one trial and
needed more than 10 h.

Here:

- **CMA-ES** (Hansen's ``cma`` package, the maintained reference implementation of the
  covariance-matrix-adaptation evolution strategy) in log10(V): the parameters are
  variances spanning orders of magnitude, and what matters is their ratios (the paper
  notes that the elements of Q and R are interdependent), which CMA-ES's learnt
  covariance follows; it is invariant to the scale of each coordinate and handles the
  bounds.  Each generation's candidates (4 + 3 ln 13 = 11 by default) run in parallel on
  the study engine (:func:`gaitsam.study.evaluate_on_cluster`: a Dask ``LocalCluster``
  or a ``tcp://`` scheduler); the training sessions are sent to the workers once.
- **The cost** (Eq. 9) is the mean over output samples of ``Σ_j (θ_ref,j − θ_j)²`` (all 18
  coordinates, SI, reference linearly interpolated, the first ``skip_s`` of each trial
  left out as the filter's start-up), summed over **several training trials**.
- **A stop on convergence**: CMA-ES ends when its steps in log10(V) are all below
  ``tol_x_log10`` or when the best cost of recent generations changes by less than
  ``tol_rel_cost`` of the progress so far (``tolfunrel``), and reports which.
  ``max_evaluations`` is a safety net only, reported as such if it is ever what stops.
- **Early stopping of hopeless candidates**: the cost accumulates as the filter runs,
  so a candidate whose partial cost exceeds ``abort_factor`` × the best complete cost
  so far is stopped; its cost is extrapolated to the whole trial (it ranks last in its
  generation either way).  A diverging filter gets ``DIVERGED_PENALTY`` × that best.

- **A start from the reference** (:func:`gaitsam.estimators.tuning_start.reference_start`): the variances that the training
  references themselves imply — the process noise from the reference's own one-step
  constant-acceleration prediction errors at the filter step, the measurement noise from
  the sensors' residuals against the reference's forward kinematics, R_θ from the spread
  of the reference about θ_M — so the search starts within a factor of a few of its
  optimum instead of orders of magnitude away.
- **A stop on stagnation** as well: the search ends when the best cost found has not
  improved by ``tol_rel_improvement`` over ``stall_generations`` generations (the cost of
  a filter is rugged: CMA-ES's own criteria, built for smooth costs, may never trigger).

Estimators never see the truth: the reference is handed to the cost, not the filter.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCa, EkfCaConfig
from gaitsam.estimators.tuning_start import truth_free
from gaitsam.session import Session

logger = logging.getLogger(__name__)

DIVERGED_PENALTY = 1e3
"""A diverged candidate costs this many times the best complete cost (CMA-ES ranks, so it is last)."""


@dataclass
class CandidateResult:
    """One candidate's cost over the training trials."""

    vector: np.ndarray
    cost: float
    complete: bool  # False when stopped early (hopeless or diverged)
    diverged: bool
    seconds: float
    cpu_seconds: float = 0.0


class _ReferenceCost:
    """Running Eq. 9 cost of one trial against its reference; says when the candidate is hopeless.

    ``projected(mean)`` maps the trial's mean cost so far to the candidate's projected
    total; the run stops once that exceeds ``abort_above`` (after 10 samples).
    """

    def __init__(self, t_ref: np.ndarray, q_ref: np.ndarray, skip_s: float, abort_above: float, projected) -> None:
        self.t_ref = np.asarray(t_ref, dtype=float)
        self.q_ref = np.asarray(q_ref, dtype=float)
        self.t_from = self.t_ref[0] + skip_s
        self.abort_above = abort_above
        self.projected = projected
        self.sum = 0.0
        self.n = 0

    def __call__(self, t: float, q: np.ndarray) -> bool:
        if t < self.t_from or t > self.t_ref[-1]:
            return False
        k = min(max(int(np.searchsorted(self.t_ref, t)), 1), self.t_ref.size - 1)
        t0, t1 = self.t_ref[k - 1], self.t_ref[k]
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        ref = (1.0 - w) * self.q_ref[k - 1] + w * self.q_ref[k]
        self.sum += float(np.sum((ref - q) ** 2))
        self.n += 1
        return self.n >= 10 and self.projected(self.mean()) > self.abort_above

    def mean(self) -> float:
        """The trial's mean cost per sample so far."""
        return self.sum / self.n if self.n else 0.0


def evaluate_candidate(item: tuple) -> CandidateResult:
    """Eq. 9 cost of the EKF-CA with one tuning vector over the training trials.

    ``item = (base_config, vector, trials, skip_s, abort_above)``; ``trials`` is a list of
    ``(session, t_ref, q_ref)``.  Module-level so that Dask workers can run it.  The
    cost is the sum over trials of the mean squared error per sample; the run stops
    once the cost of the trials done plus the current trial's mean so far times the
    trials left exceeds ``abort_above``, and reports that projection.
    """
    base, vector, trials, skip_s, abort_above = item
    wall, cpu = time.perf_counter(), time.process_time()
    est = EkfCa(EkfCaConfig(**base).with_vector(np.asarray(vector, dtype=float)))
    total = 0.0
    for i, (session, t_ref, q_ref) in enumerate(trials):
        left = len(trials) - i
        cost = _ReferenceCost(t_ref, q_ref, skip_s, abort_above, lambda mean, done=total, k=left: done + k * mean)
        traj = est.estimate(session, monitor=cost)
        times = (time.perf_counter() - wall, time.process_time() - cpu)
        if traj.diagnostics["diverged"]:
            return CandidateResult(np.asarray(vector), math.inf, False, True, *times)
        if traj.diagnostics["stopped_early"]:
            return CandidateResult(np.asarray(vector), cost.projected(cost.mean()), False, False, *times)
        total += cost.mean()
    return CandidateResult(
        np.asarray(vector), total, True, False, time.perf_counter() - wall, time.process_time() - cpu
    )


@dataclass
class TuningSettings:
    """Start, bounds and convergence criteria of the search (V in variances, steps in log10).

    Attributes
    ----------
    start, lower, upper : (13,) arrays
        Start (default: the paper's V_opt) and bounds (default: V_opt ×/÷ 1000).
    initial_step_log10 : float
        CMA-ES's initial step σ₀ in log10(V) (1: a factor of 10).
    tol_x_log10 : float
        Converged when every coordinate's step is below this (0.05: 12 %).
    tol_rel_cost : float
        Converged when the cost of recent generations varies by less than this fraction
        of the improvement since the first generation.
    max_evaluations : int
        Safety net on the number of filter runs.
    population : int or None
        Candidates per generation (None: CMA-ES's default, 11 for 13 parameters).
    abort_factor : float
        A candidate is stopped once its cost exceeds this many times the best so far.
    skip_s : float
        Seconds left out at the start of each trial (the filter's start-up from P₀).
    seed : int
        CMA-ES's random seed (the search is reproducible).
    free : tuple of str, optional
        Names (V_NAMES) to tune; the others stay at ``start``.  None: all 13.
    tied : tuple of tuples of str
        Groups of names (within ``free``) searched as one coordinate: the group's variances
        keep their ratios at ``start`` and move together (e.g. the six R_θ, whose ratios
        the reference's spread about θ_M gives).  Fewer coordinates: fewer generations.
    stall_generations : int or None
        Stop on stagnation: when the best cost found has improved by less than
        ``tol_rel_improvement`` (relative) over this many generations.  None: off.
    tol_rel_improvement : float
        See ``stall_generations``.
    """

    start: np.ndarray = field(default_factory=lambda: V_OPT.copy())
    lower: np.ndarray = field(default_factory=lambda: V_OPT * 1e-3)
    upper: np.ndarray = field(default_factory=lambda: V_OPT * 1e3)
    initial_step_log10: float = 1.0
    tol_x_log10: float = 0.05
    tol_rel_cost: float = 1e-3
    max_evaluations: int = 3000
    population: int | None = None
    abort_factor: float = 3.0
    skip_s: float = 1.0
    seed: int = 1
    free: tuple[str, ...] | None = None
    tied: tuple[tuple[str, ...], ...] = ()
    stall_generations: int | None = None
    tol_rel_improvement: float = 0.01

    def __post_init__(self) -> None:
        if self.free is not None:
            unknown = sorted(set(self.free) - set(V_NAMES))
            if unknown or not self.free:
                raise ConfigError(f"free must name some of {list(V_NAMES)}; unknown: {unknown}")
            self.free = tuple(self.free)
        self.tied = tuple(tuple(g) for g in self.tied)
        named = [n for g in self.tied for n in g]
        if any(len(g) < 2 for g in self.tied) or len(set(named)) != len(named):
            raise ConfigError(f"tied must be disjoint groups of at least two names, got {self.tied}")
        outside = sorted(set(named) - set(self.free if self.free is not None else V_NAMES))
        if outside:
            raise ConfigError(f"tied names must be free (and among {list(V_NAMES)}); not: {outside}")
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
        for name in ("initial_step_log10", "tol_x_log10", "tol_rel_cost", "abort_factor"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.abort_factor <= 1.0:
            raise ConfigError(
                f"abort_factor must be above 1 (a candidate is stopped above it × the best), got {self.abort_factor}"
            )
        if self.stall_generations is not None and (
            not isinstance(self.stall_generations, int) or self.stall_generations < 1
        ):
            raise ConfigError(f"stall_generations must be a positive integer or None, got {self.stall_generations!r}")
        if not 0.0 <= self.tol_rel_improvement < 1.0:
            raise ConfigError(f"tol_rel_improvement must be in [0, 1), got {self.tol_rel_improvement!r}")


class EkfCaTuner:
    """Solve Eq. 9 for the EKF-CA's parameters by CMA-ES on the study engine.

    Parameters
    ----------
    settings : TuningSettings, optional
    base_config : EkfCaConfig, optional
        Everything that is not tuned (stepping, occlusion, c2...); ``track_residuals`` is
        off during the search.
    client : distributed.Client, optional
        Where candidates run; by default a ``LocalCluster`` of ``n_workers`` (or the
        ``scheduler`` given), closed at the end.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler.
    n_workers : int, optional
        Size of the default local cluster (one single-threaded worker per core).

    Attributes
    ----------
    best_vector_ : (13,) array
    best_cost_ : float
    config_ : EkfCaConfig
        ``base_config`` with the best vector.
    history_ : list of dict
        Every evaluation: generation, vector, cost, complete, diverged, seconds.
    generations_ : list of dict
        Per generation: best and median cost, CMA-ES's step σ, elapsed seconds.
    n_evaluations_, seconds_, stop_reason_, converged_ :
        What the search did and why it stopped (``converged_`` False only when the
        safety net stopped it).

    Notes
    -----
    Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Eq. 9; N. Hansen, "The CMA Evolution
    Strategy: A Tutorial", arXiv:1604.00772.
    """

    def __init__(
        self,
        settings: TuningSettings | None = None,
        base_config: EkfCaConfig | None = None,
        *,
        client: Any = None,
        scheduler: str | None = None,
        n_workers: int | None = None,
    ) -> None:
        self.settings = settings if settings is not None else TuningSettings()
        self.base_config = base_config if base_config is not None else EkfCaConfig()
        self.client = client
        self.scheduler = scheduler
        self.n_workers = n_workers

    def _base_dict(self) -> dict:
        d = asdict(self.base_config)
        d["track_residuals"] = False
        return d

    def tune(self, trials: list[tuple[Session, np.ndarray, np.ndarray]]) -> EkfCaTuner:
        """Search over ``trials`` = [(session, t_ref, q_ref), ...]; returns self.

        ``q_ref`` is (N, 18) in gaitsam order, SI.  The sessions are passed without their
        truth (estimators never see it).
        """
        import cma

        from gaitsam.study import connect, evaluate_on_cluster

        trials = truth_free(trials)
        st = self.settings
        x_start = np.log10(st.start)
        coords = _coordinates(st)
        # One search coordinate per group: log10 of its first member; the others follow at
        # their start ratios, so a group's bounds are the tightest of its members'.
        lo = np.array([np.max(np.log10(st.lower[c]) - x_start[c] + x_start[c[0]]) for c in coords])
        hi = np.array([np.min(np.log10(st.upper[c]) - x_start[c] + x_start[c[0]]) for c in coords])
        x0 = np.array([x_start[c[0]] for c in coords])
        own = self.client is None
        client = connect(self.scheduler, n_workers=self.n_workers) if own else self.client
        wall = time.perf_counter()
        self.history_: list[dict] = []
        self.generations_: list[dict] = []
        try:
            shared = client.scatter(trials, broadcast=True)
            options = {
                "bounds": [lo.tolist(), hi.tolist()],
                "tolx": st.tol_x_log10,
                "tolfunrel": st.tol_rel_cost,
                "tolfun": 0.0,
                "tolfunhist": 0.0,
                "maxfevals": st.max_evaluations,
                "seed": st.seed,
                "verbose": -9,
            }
            if st.population is not None:
                options["popsize"] = st.population
            es = cma.CMAEvolutionStrategy(x0.tolist(), st.initial_step_log10, options)
            best = (math.inf, 10.0**x_start)
            stalled = False
            while not es.stop() and not stalled:
                X = es.ask()
                vectors = []
                for x in X:
                    full = x_start.copy()
                    for c, xi in zip(coords, x):
                        full[c] = x_start[c] - x_start[c[0]] + xi
                    vectors.append(10.0**full)
                abort = st.abort_factor * best[0]
                items = [(self._base_dict(), v, shared, st.skip_s, abort) for v in vectors]
                results = evaluate_on_cluster(evaluate_candidate, items, client=client)
                finite = [r.cost for r in results if r.complete]
                if finite and min(finite) < best[0]:
                    r = min((r for r in results if r.complete), key=lambda r: r.cost)
                    best = (r.cost, r.vector)
                ceiling = max([r.cost for r in results if np.isfinite(r.cost)] + [best[0]])
                costs = [r.cost if np.isfinite(r.cost) else DIVERGED_PENALTY * ceiling for r in results]
                es.tell(X, costs)
                for r in results:
                    self._record(r, len(self.generations_))
                self.generations_.append(
                    {
                        "generation": len(self.generations_),
                        "best_cost": float(min(costs)),
                        "median_cost": float(np.median(costs)),
                        "best_so_far": float(best[0]),
                        "sigma_log10": float(es.sigma),
                        "seconds": time.perf_counter() - wall,
                    }
                )
                g = self.generations_[-1]
                logger.info(
                    "generation %d: best %.4g (so far %.4g), median %.4g, sigma %.3f, %d runs, %.0f s",
                    g["generation"], g["best_cost"], g["best_so_far"], g["median_cost"], g["sigma_log10"],
                    len(self.history_), g["seconds"],
                )  # fmt: skip
                stalled = self._stalled()
            stop = dict(es.stop())
            if stalled:
                stop["stagnation"] = st.stall_generations
        finally:
            if own:
                cluster = getattr(client, "cluster", None)
                client.close()
                if cluster is not None:
                    cluster.close()
        self.stop_reason_ = ", ".join(sorted(stop))
        self.converged_ = "maxfevals" not in stop
        self.best_cost_, self.best_vector_ = float(best[0]), np.asarray(best[1], dtype=float)
        self.config_ = self.base_config.with_vector(self.best_vector_)
        self.n_evaluations_ = len(self.history_)
        self.seconds_ = time.perf_counter() - wall
        return self

    def _stalled(self) -> bool:
        """Whether the best cost so far has improved by less than ``tol_rel_improvement`` over
        the last ``stall_generations`` generations (the filter's cost is rugged: CMA-ES's own
        criteria, built for smooth costs, may not trigger for long)."""
        k = self.settings.stall_generations
        if k is None or len(self.generations_) <= k:
            return False
        now, then = self.generations_[-1]["best_so_far"], self.generations_[-1 - k]["best_so_far"]
        return bool(np.isfinite(then) and now > (1.0 - self.settings.tol_rel_improvement) * then)

    def _record(self, r: CandidateResult, generation: int) -> None:
        self.history_.append(
            {
                "generation": generation,
                "vector": r.vector.tolist(),
                "cost": r.cost,
                "complete": r.complete,
                "diverged": r.diverged,
                "seconds": r.seconds,
                "cpu_seconds": r.cpu_seconds,
            }
        )


def _coordinates(settings: TuningSettings) -> list[np.ndarray]:
    """The search's coordinates: index arrays into V, one per free name or tied group."""
    free = V_NAMES if settings.free is None else settings.free
    group_of = {n: g for g in settings.tied for n in g}
    out, seen = [], set()
    for name in V_NAMES:
        if name not in free or name in seen:
            continue
        group = group_of.get(name, (name,))
        seen.update(group)
        out.append(np.array([V_NAMES.index(n) for n in group]))
    return out
