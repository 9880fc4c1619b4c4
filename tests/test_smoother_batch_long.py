"""Long trials in overlapping windows (slow: tens of seconds of simulated gait)."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.conventions import ROTATION_INDICES
from gaitsam.estimators.smoother import BatchSmoother, SmootherConfig

sim = pytest.importorskip("gaitsam.sim.simulate", reason="the simulator is needed for behavioural tests")


@pytest.mark.slow
def test_windowed_long_trial_matches_one_window():
    """A 24 s paper2021 trial in 8 s windows (2 s overlap) agrees with one 24 s solve:
    the hand-over at mid-overlap leaves no step, and memory stays per window."""
    session = sim.simulate_session("paper2021", duration=24.0, seed=6)
    whole = BatchSmoother(SmootherConfig(window_s=30.0)).estimate(session)
    windowed = BatchSmoother(SmootherConfig(window_s=8.0, window_overlap_s=2.0)).estimate(session)
    assert windowed.diagnostics["windows"] >= 3
    assert np.array_equal(windowed.t, whole.t)
    diff = np.rad2deg(windowed.q - whole.q)[:, ROTATION_INDICES]
    assert np.sqrt(np.mean(diff**2)) < 0.5
    # No jump at the hand-overs: frame-to-frame changes stay as smooth as in the single solve.
    step_windowed = np.abs(np.diff(windowed.q[:, ROTATION_INDICES], axis=0)).max()
    step_whole = np.abs(np.diff(whole.q[:, ROTATION_INDICES], axis=0)).max()
    assert step_windowed < 1.5 * step_whole
    assert np.all(np.isfinite(windowed.q_cov))
