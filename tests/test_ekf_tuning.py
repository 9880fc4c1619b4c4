"""EKF-CA tuning (paper Eq. 9): the search lowers the cost, respects bounds, prunes early."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCaConfig
from gaitsam.estimators.tuning import EkfCaTuner, TuningSettings, evaluate_candidate
from gaitsam.sim import simulate_session


@pytest.fixture(scope="module")
def trial():
    session = simulate_session("ideal", duration=0.8, seed=3)
    return session, session.truth.t, session.truth.q


def test_search_improves_on_a_poor_start_within_bounds(trial):
    start = V_OPT.copy()
    lower, upper = V_OPT * 1e-4, V_OPT * 10.0
    free = ("q_theta", "r_p", "r_q")  # 6 polls per iteration keeps the test short
    settings = TuningSettings(
        start=start, lower=lower, upper=upper, initial_step_log10=1.0, max_evaluations=8, free=free
    )
    with ThreadPoolExecutor(max_workers=2) as pool:
        tuner = EkfCaTuner(settings, executor=pool).tune([trial])
    first = tuner.history_[0]["cost"]
    assert tuner.best_cost_ < 0.7 * first  # V_opt is poor on noise-free data; the search finds better
    assert np.all(tuner.best_vector_ >= lower * (1 - 1e-9)) and np.all(tuner.best_vector_ <= upper * (1 + 1e-9))
    assert tuner.n_evaluations_ == len(tuner.history_) <= 8 + 6
    fixed = [i for i, n in enumerate(V_NAMES) if n not in free]
    np.testing.assert_allclose(tuner.best_vector_[fixed], start[fixed])
    # Early stopping: some candidates were cut short once they could no longer win.
    assert any(not h["complete"] for h in tuner.history_[1:])
    np.testing.assert_allclose(tuner.config_.vector(), tuner.best_vector_)
    # The reported cost is reproducible by a full evaluation of the best vector.
    again = evaluate_candidate(tuner._base_dict(), tuner.best_vector_, [trial], np.inf)
    assert again.complete and again.cost == pytest.approx(tuner.best_cost_, rel=1e-9)


def test_early_stopped_candidate_reports_a_cost_above_the_threshold(trial):
    base = {**EkfCaConfig().__dict__, "track_residuals": False}
    full = evaluate_candidate(base, V_OPT, [trial], np.inf)
    cut = evaluate_candidate(base, V_OPT, [trial], 0.1 * full.cost)
    assert full.complete and not cut.complete
    assert 0.1 * full.cost < cut.cost <= full.cost


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="13 values"):
        TuningSettings(start=np.ones(12))
    with pytest.raises(ConfigError, match="positive variances"):
        TuningSettings(lower=-np.ones(13))
    with pytest.raises(ConfigError, match="free must name some of"):
        TuningSettings(free=("q_typo",))
    with pytest.raises(ConfigError, match="lower bound above upper bound"):
        TuningSettings(lower=V_OPT * 2, upper=V_OPT)
