"""The gait chain on the output of every registered estimator, against the simulated truth.

Each estimator outputs at its own times (a filter at every camera frame of two
cameras 4 ms apart, smoothers at capture or IMU times); the gait chain must give the
truth's strides and GDI from any of them.  The tolerances are those of a working chain
on an 8 s trial (a broken one gave strides of 0.04–0.19 m against 1.30 m and GDI 41–58
against 92–99); the accuracy of each estimator is measured by the benchmarks in ``scripts/``.
"""

from __future__ import annotations

import pytest

from gaitsam.estimators.registry import ESTIMATORS, make_estimator
from gaitsam.gait.trial import analyse_gait, stride_errors
from gaitsam.sim import simulate_session
from gaitsam.trajectory import Trajectory

SLOW = {"fg-fs", "isam2", "fixed-lag"}
"""Over 4 s each on this trial: run with ``-m slow``."""


@pytest.fixture(scope="module")
def trial():
    session = simulate_session("paper2021", duration=8.0, seed=3)
    truth = Trajectory(t=session.truth.t, q=session.truth.q, method="truth")
    return session, analyse_gait(truth, session.truth.subject, belt_speed=session.belt_speed)


def _params():
    for name in ESTIMATORS:
        marks = [pytest.mark.slow] if name in SLOW else []
        if name == "ekf-ca":
            marks.append(
                pytest.mark.xfail(
                    strict=True,
                    reason="EKF-CA at the paper's V_opt is 15-18 deg off on this simulator (see scripts/results)",
                )
            )
        if name == "opensim-ik":
            marks.append(
                pytest.mark.xfail(
                    strict=True,
                    reason="per-frame OpenSim IK on the bracelet markers has no temporal prior: its strides hold, "
                    "but its frame-to-frame noise puts the right GDI 17 points off the truth on this trial",
                )
            )
        yield pytest.param(name, marks=marks)


@pytest.mark.parametrize("method", list(_params()))
def test_gait_outputs_of_every_method_match_the_truth(trial, method: str) -> None:
    session, truth = trial
    trajectory = make_estimator(method).estimate(session)
    gait = analyse_gait(trajectory, session.subject, belt_speed=session.belt_speed, session_name=session.name)
    assert gait["events"]["overground"] is False
    assert not any(n.startswith("WARNING") for n in gait["notes"]), gait["notes"]
    errors = stride_errors(gait["strides"], truth["strides"])
    for side in ("r", "l"):
        e = errors[side]
        assert e["n_matched"] >= e["n_reference"] - 1, (side, e)
        assert e["nrmsd_percent"] <= 5.0, (side, e)
        assert abs(gait["gdi"][side]["gdi"] - truth["gdi"][side]["gdi"]) <= 8.0, (side, gait["gdi"][side])
