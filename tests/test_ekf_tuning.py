"""EKF-CA tuning (paper Eq. 9): CMA-ES lowers the cost within bounds and stops on convergence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gaitsam.conventions import LEG_INDICES, ROTATION_INDICES, THETA_M
from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCaConfig
from gaitsam.estimators.tuning import (
    EkfCaTuner,
    TuningSettings,
    _coordinates,
    evaluate_candidate,
)
from gaitsam.estimators.tuning_start import reference_start
from gaitsam.sim import simulate_session
from gaitsam.streams import ImuStream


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


# ---------------------------------------------------------------- the start from the references
@pytest.fixture(scope="module")
def ideal_trial():
    session = simulate_session("ideal", duration=2.0, seed=5)
    return session, session.truth.times_on_camera_clock(), session.truth.q


def test_reference_start_gives_the_constant_acceleration_errors_of_a_sinusoid(ideal_trial):
    # θ_j = A_j sin(ωt + φ_j) on a fine grid: Eq. 5's one-step errors at T_s have closed forms.
    session, _, _ = ideal_trial
    t = np.arange(0.0, 2.0, 1e-3)
    w = 2 * np.pi * 1.5
    A = np.linspace(0.05, 0.6, 18)
    phi = np.linspace(0.0, 3.0, 18)
    q = A * np.sin(w * t[:, None] + phi)
    V = reference_start([(session, t, q)])
    dt = EkfCaConfig().reference_step_s
    s = np.arange(0.0, 2.0 - dt, dt)[:, None] + phi / w  # the filter-step grid, per joint's phase

    def th(x):
        return A * np.sin(w * x)

    def thd(x):
        return A * w * np.cos(w * x)

    def thdd(x):
        return -A * w * w * np.sin(w * x)

    rot = ROTATION_INDICES
    q_theta = np.var(th(s + dt) - th(s) - dt * thd(s) - 0.5 * dt * dt * thdd(s), axis=0)[rot].mean()
    q_theta_dot = np.var(thd(s + dt) - thd(s) - dt * thdd(s), axis=0)[rot].mean()
    q_theta_ddot = np.var(thdd(s + dt) - thdd(s), axis=0)[rot].mean()
    np.testing.assert_allclose(V[:3], [q_theta, q_theta_dot, q_theta_ddot], rtol=0.02)
    d = q[:, LEG_INDICES] - THETA_M[LEG_INDICES]
    np.testing.assert_allclose(V[7:], 0.5 * (np.mean(d**4, 0)[:6] + np.mean(d**4, 0)[6:]), rtol=0.02)


def test_reference_start_measures_the_sensor_noise_against_the_reference(ideal_trial):
    session, t_ref, q_ref = ideal_trial
    clean = reference_start([ideal_trial])
    assert clean[3] < 1e-8 and clean[4] < 1e-8  # noise-free markers: FK of the truth
    assert clean[6] < 1e-6  # noise-free gyroscopes
    rng = np.random.default_rng(0)
    noisy_imu = {
        u: ImuStream(s.t, s.acc + rng.normal(0.0, 0.3, s.acc.shape), s.gyro + rng.normal(0.0, 0.05, s.gyro.shape))
        for u, s in session.imu.items()
    }
    noisy = reference_start([(replace(session, imu=noisy_imu), t_ref, q_ref)], stride=1)
    assert noisy[5] - clean[5] == pytest.approx(0.3**2, rel=0.1)
    assert noisy[6] - clean[6] == pytest.approx(0.05**2, rel=0.1)


def test_stagnation_is_a_stop_on_the_best_cost_so_far():
    tuner = EkfCaTuner(TuningSettings(stall_generations=2, tol_rel_improvement=0.01))
    tuner.generations_ = [{"best_so_far": c} for c in (10.0, 9.0, 8.0)]
    assert not tuner._stalled()  # 20 % better over two generations
    tuner.generations_ = [{"best_so_far": c} for c in (10.0, 9.97, 9.95)]
    assert tuner._stalled()  # 0.5 % better
    tuner.generations_ = [{"best_so_far": c} for c in (9.97, 9.95)]
    assert not tuner._stalled()  # not yet two generations to compare
    assert not EkfCaTuner(TuningSettings())._stalled()  # off by default


@pytest.mark.slow
def test_a_stalled_search_stops_and_says_so_and_tied_variances_keep_their_ratio(trials):
    settings = TuningSettings(
        population=4, max_evaluations=200, skip_s=0.2, free=("q_theta", "r_p", "r_q"), tied=(("r_p", "r_q"),),
        stall_generations=2, tol_rel_improvement=0.999999,  # no candidate gains a factor 10⁶: stalls after 2
    )  # fmt: skip
    tuner = EkfCaTuner(settings, n_workers=2).tune(trials[:1])
    assert "stagnation" in tuner.stop_reason_ and tuner.converged_
    assert len(tuner.generations_) == 3 and tuner.n_evaluations_ == 12
    V = np.array([h["vector"] for h in tuner.history_])
    p, q = V_NAMES.index("r_p"), V_NAMES.index("r_q")
    np.testing.assert_allclose(V[:, p] / V[:, q], V_OPT[p] / V_OPT[q], rtol=1e-12)  # one coordinate
    assert np.unique(V[:, p]).size == 12 and np.unique(V[:, V_NAMES.index("q_theta")]).size == 12


def test_tied_groups_are_one_coordinate_within_every_members_bounds():
    st = TuningSettings(tied=(("r_p", "r_q"),), lower=V_OPT / 10, upper=V_OPT * 10)
    coords = _coordinates(st)
    assert len(coords) == 12 and [V_NAMES[i] for i in coords[3]] == ["r_p", "r_q"]
    with pytest.raises(ConfigError, match="tied names must be free"):
        TuningSettings(free=("q_theta", "r_p"), tied=(("r_p", "r_q"),))
    with pytest.raises(ConfigError, match="disjoint groups"):
        TuningSettings(tied=(("r_p", "r_q"), ("r_q", "r_a")))


def test_bad_stagnation_settings_are_refused():
    with pytest.raises(ConfigError, match="stall_generations"):
        TuningSettings(stall_generations=0)
    with pytest.raises(ConfigError, match="tol_rel_improvement"):
        TuningSettings(tol_rel_improvement=1.5)
