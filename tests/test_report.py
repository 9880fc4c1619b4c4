"""Figures and the HTML report, checked against known answers.

The session is the analytic gait of ``test_results`` and the estimate its
``truth-offset`` double, so cycle-normalised curves, covariance bands, marker
visibility and Fourier-fit residuals all have exact expected values.
"""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX, RAD2DEG
from gaitsam.pipeline import run_session
from gaitsam.report.figures import (
    cycle_curves,
    fourier_fit_rmsd,
    kinematics_grid,
    save_figure,
    visibility_over_cycle,
)
from gaitsam.report.html import figures_folder, run_report
from gaitsam.results import RunResults
from gaitsam.session import Session
from test_results import STRIDE_HZ, TruthOffset, gait_coordinates, make_session


@pytest.fixture(scope="module")
def session_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("report") / "walk"
    make_session("walk", duration=5.0).save(folder)
    return folder


@pytest.fixture(scope="module")
def two_runs(session_folder, tmp_path_factory):
    """Results of the truth itself (A) and of the truth 2° off on every angle (B)."""
    from gaitsam.estimators import registry

    out = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(
            registry.ESTIMATORS,
            "truth-offset",
            registry.EstimatorEntry(TruthOffset.__module__, "TruthOffset", "OffsetConfig", None, "test double"),
        )
        a = run_session(session_folder, "truth-offset", out / "A", overrides={"offset_deg": 0.0})
        b = run_session(session_folder, "truth-offset", out / "B", overrides={"offset_deg": 2.0})
    return {"A": RunResults.load(a), "B": RunResults.load(b)}


def test_cycle_curves_are_the_truth_normalised_with_clinical_signs(two_runs, session_folder):
    session = Session.load(session_folder)
    res = two_runs["A"]
    data = cycle_curves(res.trajectory, session.subject, res.events)
    for side in ("r", "l"):
        strides = res.events["strides"][side]
        assert data[side]["n"] == len(strides) >= 2
        for k, (a, b) in enumerate(strides):
            q, _, _ = gait_coordinates(np.linspace(a, b, 101))
            # Clinical knee flexion is −knee_angle; hip flexion keeps OpenSim's sign.
            knee = -q[:, COORDINATE_INDEX[f"knee_angle_{side}"]] * RAD2DEG
            hip = q[:, COORDINATE_INDEX[f"hip_flexion_{side}"]] * RAD2DEG
            # The results' trajectory samples the truth at 60 Hz: linear interpolation error only.
            assert data[side]["curves"]["knee_flexion"][k] == pytest.approx(knee, abs=0.15)
            assert data[side]["curves"]["hip_flexion"][k] == pytest.approx(hip, abs=0.15)
        # The double's covariance is (1°)² on every coordinate: a 1° band everywhere.
        assert data[side]["sigma"]["knee_flexion"] == pytest.approx(np.ones((len(strides), 101)))
        assert all(0.0 < p < 100.0 for p in data[side]["toe_off_percent"])


def test_kinematics_grid_writes_png_and_svg(two_runs, session_folder, tmp_path):
    session = Session.load(session_folder)
    fig = kinematics_grid(two_runs["B"].trajectory, session.subject, two_runs["B"].events)
    titles = [ax.get_title() for ax in fig.axes]
    assert "Knee flexion" in titles and "Foot progression (int +)" in titles
    paths = save_figure(fig, tmp_path / "fig", "grid")
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert b"<svg" in paths["svg"].read_bytes()[:500]
    assert kinematics_grid(two_runs["B"].trajectory, session.subject, None) is None


def test_kinematics_axes_follow_the_curves_and_bands_are_claimed_only_when_drawn(two_runs, session_folder):
    """A filter's 1σ of hundreds of degrees (EKF-CA with V_opt) must not set the axes, and a
    method without covariance must not be captioned with bands it does not have."""
    from dataclasses import replace

    session = Session.load(session_folder)
    traj = two_runs["B"].trajectory
    plain = kinematics_grid(traj, session.subject, two_runs["B"].events)
    assert plain.gaitsam_bands == {"drawn": True, "clipped": False} and "±2σ" in plain.texts[0].get_text()
    wide = kinematics_grid(replace(traj, q_cov=traj.q_cov * 1e4), session.subject, two_runs["B"].events)  # σ = 100°
    assert wide.gaitsam_bands == {"drawn": True, "clipped": True} and "clipped" in wide.texts[0].get_text()
    knee = next(ax for ax in wide.axes if ax.get_title() == "Knee flexion")
    lo, hi = knee.get_ylim()
    knee_ref = next(ax for ax in plain.axes if ax.get_title() == "Knee flexion").get_ylim()
    assert lo >= knee_ref[0] - 60.0 and hi <= knee_ref[1] + 60.0  # at most half the curves' range more
    assert hi - lo <= 2.0 * (knee_ref[1] - knee_ref[0]) < 200.0  # the curves and the normal band, not ±200°
    bare = kinematics_grid(replace(traj, q_cov=None), session.subject, two_runs["B"].events)
    assert bare.gaitsam_bands == {"drawn": False, "clipped": False}
    assert "±2σ" not in bare.texts[0].get_text() and "band" not in bare.texts[0].get_text()


def test_marker_visibility_counts_seen_frames(two_runs, session_folder):
    session = Session.load(session_folder)
    obs = session.markers
    # Hide the heel_r central marker in every other camera frame.
    hidden = (obs.unit == "heel_r") & (obs.frame % 2 == 0)
    session.markers = obs.select(~hidden)
    vis = visibility_over_cycle(session, two_runs["A"].events, n_bins=10)
    assert vis["sacrum"]["central"] == pytest.approx(np.ones(10))
    assert vis["heel_r"]["central"] == pytest.approx(np.full(10, 0.5), abs=0.12)
    assert np.all(vis["heel_l"]["left"] == 0.0)  # side markers are never observed in this session


def test_fourier_fit_of_a_pure_sinusoid_has_no_residual():
    t = np.arange(0.0, 5.0, 0.01)
    q, _, _ = gait_coordinates(t)
    rmsd = fourier_fit_rmsd(t, q, STRIDE_HZ, harmonics=(1, 2))
    assert rmsd[1]["hip_flexion_r"] == pytest.approx(0.0, abs=1e-9)
    assert rmsd[2]["knee_angle_r"] == pytest.approx(0.0, abs=1e-9)


def test_html_report_is_self_contained_with_tables_and_figures(two_runs, session_folder, tmp_path):
    session = Session.load(session_folder)
    html_path = run_report(two_runs, session, tmp_path / "report.html", svg=False)
    html = html_path.read_text(encoding="utf-8")
    # Offline: no external script, style sheet or image.
    assert not re.search(r"""(src|href)\s*=\s*['"]?(https?:|//)""", html)
    images = re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", html)
    assert len(images) >= 5
    assert all(base64.b64decode(img)[:4] == b"\x89PNG" for img in images)
    for caption in (
        "clinical kinematics",
        "paper Fig. 7",
        "paper Fig. 8",
        "paper Fig. 6",
        "Marker visibility",
        "Spatio-temporal parameters",
        "Tracking residuals",
    ):
        assert caption in html
    # Table I of this session: A is the truth (RMSD 0), B is 2° off on every angle.
    row = re.search(r"<tr><td>Hip Flex\./Ext\.</td><td>deg</td><td>([^<]+)</td><td>([^<]+)</td><td>([^<]+)</td>", html)
    assert row is not None
    assert float(row.group(1)) == pytest.approx(0.0, abs=0.005)
    assert float(row.group(3)) == pytest.approx(2.0, abs=0.005)
    pngs = sorted(p.name for p in figures_folder(html_path).glob("*.png"))
    assert "kinematics_grid_A.png" in pngs and "fig8_legs.png" in pngs
    # The results folders were only read: their manifests still verify.
    assert all(RunResults.load(r.folder) for r in two_runs.values())


def test_tracking_residuals_vanish_for_the_exact_motion(session_folder):
    from gaitsam.report.figures import tracking_residuals
    from gaitsam.trajectory import Trajectory

    session = Session.load(session_folder)
    t = session.imu["sacrum"].t
    q, v, a = gait_coordinates(t)
    exact = Trajectory(t=t, q=q, v=v, a=a, method="exact")
    res = tracking_residuals(exact, session)
    for unit in ("sacrum", "heel_r", "heel_l"):
        # The session's IMU signals and marker poses are this motion through the same model.
        assert res[unit]["acc"] == pytest.approx(0.0, abs=1e-6)
        assert res[unit]["gyro"] == pytest.approx(0.0, abs=1e-6)
        # Markers at 60 Hz see q linearly interpolated between the 100 Hz samples: < 0.5 mm.
        assert res[unit]["position"] == pytest.approx(0.0, abs=5e-4)
    # A 1 cm forward shift of the pelvis moves every marker by 1 cm and leaves the IMUs unchanged.
    q_shift = q.copy()
    q_shift[:, COORDINATE_INDEX["pelvis_tx"]] += 0.01
    res = tracking_residuals(Trajectory(t=t, q=q_shift, v=v, a=a), session)
    assert res["mean"]["position"] == pytest.approx(0.01, abs=5e-4)
    assert res["mean"]["acc"] == pytest.approx(0.0, abs=1e-6)
