"""EKF-CA tuning (paper Eq. 9): CMA-ES lowers the cost within bounds and stops on convergence."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCaConfig
from gaitsam.estimators.tuning import EkfCaTuner, TuningSettings, evaluate_candidate
from gaitsam.sim import simulate_session


@pytest.fixture(scope="module")
def trials():
    out = []
    for seed in (3, 4):
        session = simulate_session("ideal", duration=1.0, seed=seed)
        out.append((session, session.truth.t, session.truth.q))
    return out


def _base() -> dict:
    return {**EkfCaConfig().__dict__, "track_residuals": False}


@pytest.mark.slow
def test_search_converges_below_the_start_within_bounds(trials):
    free = ("q_theta", "r_p", "r_q")
    lower, upper = V_OPT * 1e-4, V_OPT * 10.0
    settings = TuningSettings(
        lower=lower,
        upper=upper,
        initial_step_log10=1.0,
        tol_x_log10=0.3,  # coarse, so that the test converges in a few generations
        population=6,
        max_evaluations=120,
        skip_s=0.2,
        free=free,
    )
    tuner = EkfCaTuner(settings, n_workers=2).tune(trials)
    start = evaluate_candidate((_base(), V_OPT, trials, 0.2, np.inf))
    assert tuner.converged_ and "maxfevals" not in tuner.stop_reason_
    assert tuner.n_evaluations_ == len(tuner.history_) < 120
    assert tuner.best_cost_ < 0.7 * start.cost  # V_opt is poor on noise-free data; the search finds better
    assert np.all(tuner.best_vector_ >= lower * (1 - 1e-9)) and np.all(tuner.best_vector_ <= upper * (1 + 1e-9))
    fixed = [i for i, n in enumerate(V_NAMES) if n not in free]
    np.testing.assert_allclose(tuner.best_vector_[fixed], V_OPT[fixed])
    np.testing.assert_allclose(tuner.config_.vector(), tuner.best_vector_)
    assert [g["generation"] for g in tuner.generations_] == list(range(len(tuner.generations_)))
    # The reported cost is reproducible by a full evaluation of the best vector, over both trials.
    again = evaluate_candidate((_base(), tuner.best_vector_, trials, 0.2, np.inf))
    assert again.complete and again.cost == pytest.approx(tuner.best_cost_, rel=1e-9)


def test_the_safety_net_is_reported_as_no_convergence(trials):
    settings = TuningSettings(population=4, max_evaluations=8, skip_s=0.2, free=("q_theta", "r_p"))
    tuner = EkfCaTuner(settings, n_workers=2).tune(trials[:1])
    assert not tuner.converged_ and "maxfevals" in tuner.stop_reason_
    assert 8 <= tuner.n_evaluations_ <= 8 + 4 and len(tuner.generations_) == tuner.n_evaluations_ // 4
    assert np.isfinite(tuner.best_cost_) and tuner.best_cost_ == min(h["cost"] for h in tuner.history_ if h["complete"])


def test_a_hopeless_candidate_is_stopped_with_its_projected_cost(trials):
    full = evaluate_candidate((_base(), V_OPT, trials, 0.2, np.inf))
    cut = evaluate_candidate((_base(), V_OPT, trials, 0.2, 0.2 * full.cost))
    assert full.complete and not cut.complete and not cut.diverged
    assert cut.cost > 0.2 * full.cost
    assert cut.seconds < full.seconds


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="13 values"):
        TuningSettings(start=np.ones(12))
    with pytest.raises(ConfigError, match="positive variances"):
        TuningSettings(lower=-np.ones(13))
    with pytest.raises(ConfigError, match="free must name some of"):
        TuningSettings(free=("q_typo",))
    with pytest.raises(ConfigError, match="lower bound above upper bound"):
        TuningSettings(lower=V_OPT * 2, upper=V_OPT)
    with pytest.raises(ConfigError, match="abort_factor must be above 1"):
        TuningSettings(abort_factor=0.5)
