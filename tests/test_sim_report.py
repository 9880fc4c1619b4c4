"""scripts/sim_report.py on a small paper2021 session: the figures the paper reports."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from gaitsam.conventions import UNIT_NAMES
from gaitsam.sim import load_preset


@pytest.fixture(scope="module")
def sim_report(repo_root):
    spec = importlib.util.spec_from_file_location("sim_report", repo_root / "scripts" / "sim_report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def report(sim_report, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "report.json"
    assert sim_report.main(["--preset", "paper2021", "--duration", "15", "--seed", "3", "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_heel_markers_vanish_after_toe_off(report):
    for unit in ("heel_r", "heel_l"):
        vis = report["visibility"][unit]
        assert 55 < vis["toe_off_percent"] < 72
        assert vis["central"]["after_toe_off"] < 0.2
        assert vis["central"]["overall"] > 0.7  # 72–80 % for the Fukuchi WBDS01 walker
        # In mid-stance (20–50 %) every camera sees the unit, and nearly so at heel rise
        # (50–60 %, the heel turning towards the floor); around heel strike the other leg
        # hides it from one camera part of the time.
        assert min(vis["any"]["per_10_percent_of_cycle"][2:5]) > 0.95
        assert vis["any"]["per_10_percent_of_cycle"][5] > 0.9
        assert vis["any"]["per_10_percent_of_cycle"][0] < 0.95
    assert report["visibility"]["sacrum"]["any"]["overall"] > 0.99
    # Fusing the cameras and the side markers, the heel unit is still lost most around
    # toe-off (60–80 % of the cycle) and always seen in stance.
    for unit in ("heel_r", "heel_l"):
        bins = report["visibility"][unit]["any_camera"]["per_10_percent_of_cycle"]
        assert int(np.argmin(bins)) in (6, 7) and min(bins) < 0.7
        assert min(bins[:5]) > 0.98


def test_imu_noise_is_reported_at_the_configured_level(report):
    config = load_preset("paper2021")
    for unit in UNIT_NAMES:
        imu = report["imu"][unit]
        gyro = config.imu.gyroscope.noise_density * config.imu.rate_hz**0.5
        acc = config.imu.accelerometer.noise_density * config.imu.rate_hz**0.5
        assert imu["gyro"]["white_noise_std"] == pytest.approx(gyro, rel=0.1)
        assert imu["acc"]["white_noise_std"] == pytest.approx(acc, rel=0.1)
        # What no rigid model explains (noise + soft-tissue artefact) is of the paper's order.
        assert 0.01 < imu["gyro"]["rigid_model_residual_rms"] < 0.1
        assert imu["acc"]["rigid_model_residual_rms"] > imu["acc"]["white_noise_std"]


def test_raw_marker_stride_length_error_is_of_the_papers_order(report):
    for side in ("r", "l"):
        strides = report["strides"][side]
        assert strides["matched_strides"] >= 8
        assert 0.008 < strides["raw_marker_rmsd_m"] < 0.05
        assert 1.0 < strides["true_stride_length_mean_m"] < 1.7
    heel = report["stance_heel_velocity"]
    for side in ("r", "l"):
        assert heel[side]["mean_m_s"] == pytest.approx(heel["minus_belt_speed_m_s"], rel=0.06)


def test_true_kinematics_of_the_paper2021_walker_score_a_healthy_gdi(report):
    """The shipped GDI basis (Fukuchi 2018 controls) rates the simulated truth as healthy:
    the paper2021 preset is driven by a Fukuchi control (WBDS01 T05, ~92 right / ~98 left);
    the posterior-tilted Gait2392 trial scores ~85."""
    gdi = report["truth_gdi"]
    for side in ("r", "l"):
        assert gdi[side]["strides"] >= 8
        assert gdi[side]["mean"] > 90.0
