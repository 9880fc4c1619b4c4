"""Gait events, stride lengths, GDI and GPS against real reference recordings (../shared/data)."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.gait.reference_checks import (
    c3d_events_check,
    gaitmap_check,
    gdi_controls_check,
    gps_controls_check,
    treadmill_force_plate_check,
    treadmill_grf_check,
)


def test_treadmill_heel_strikes_against_force_plate(shared_data) -> None:
    out = treadmill_force_plate_check(shared_data / "treadmill" / "leg2d_rawdata_treadmill_subject7.txt")
    err = out["heel_strike_error_ms"]
    assert out["unmatched_contacts"] == 0 and err["n"] == 3
    # The plate is quiet (SD ~0.75 N), so the 3 SD onset is ~2 N.  Measured: Zeni's strikes (heel most
    # anterior relative to the greater trochanter) at +1, -25 and -4 ms from the force onsets.
    assert 1.5 < out["onset_threshold_n"] < 3.0
    assert err["max_abs"] < 30.0
    # The heel touches the belt with 2-10 N for 30-55 ms before the limb is loaded: a fixed 20 N
    # threshold dates every contact that much later, and Zeni then looks 54 ms early.
    fixed = out["heel_strike_error_ms_by_contact_definition"]["fixed_20n_first_sample"]
    assert -60.0 < fixed["mean"] < -45.0 and fixed["sd"] < 5.0
    assert out["detection_after_onset_ms"]["min"] > 25.0
    # Kinematic landing (heel lowest) and force onset agree within 35 ms; Zeni's strikes within 10 ms of it.
    landing = np.array(out["heel_lowest_before_contact_s"])
    assert out["onset_after_heel_lowest_ms"]["max_abs"] < 35.0
    assert np.max(np.abs(np.array(out["zeni_heel_strikes_s"]) - landing)) < 0.010
    assert 0.8 < out["estimated_belt_speed_m_per_s"] < 1.2


def test_treadmill_vertical_force_gives_a_physiological_gait(shared_data) -> None:
    out = treadmill_grf_check(shared_data / "treadmill" / "example_vertical_grf.csv")
    # A noisy plate (SD ~7 N): the onset threshold is capped at the 20 N detection threshold.
    assert out["plate_noise_sd_n"] > 4.0 and out["onset_threshold_n"] == pytest.approx(20.0)
    assert out["contacts"] >= 45
    # Three one-sample spikes just above 20 N (one 40 ms after a toe-off) are rejected, not taken
    # as strides or as a longer stance.
    assert len(out["rejected_bursts"]) == 3
    assert out["stride_time_s"]["max"] < 1.3 and out["stride_time_s"]["min"] > 1.1
    assert out["stride_time_cv_percent"] < 3.0  # healthy adults: 1-3 %
    assert 58.0 < out["stance_percent"]["mean"] < 68.0  # about 60 %, a little more at slow speed


def test_gaitmap_initial_contacts_and_stride_lengths(shared_data) -> None:
    out = gaitmap_check(shared_data / "imu" / "gaitmap_example")
    for side in ("l", "r"):
        assert out["sides"][side]["unmatched_reference_ic"] == 0
    assert out["ic_error_frames"]["n"] == 57
    assert out["ic_error_frames"]["max_abs"] <= 2.0  # within 2 mocap frames (20 ms)
    # Heel-marker stride length between the reference's stride borders: within 1 cm of the
    # reference per-stride heel positions (median 1.38 m).
    assert out["stride_length_error_reference_borders_cm"]["max_abs"] < 1.0
    assert out["sides"]["l"]["stride_length_reference_median_m"] == pytest.approx(1.38, abs=0.01)
    # gaitsam's own strides (between detected heel strikes): median within 1 cm, > 90 % within 1 cm;
    # the outliers are the strides at the turn and at the ends of each 20 m bout.
    assert abs(out["stride_length_error_detected_strides_cm"]["median"]) < 1.0
    assert out["stride_length_detected_fraction_within_1cm"] > 0.9


def test_c3d_events_against_stored_events(shared_data) -> None:
    out = c3d_events_check(shared_data / "c3d" / "c3dorg_gait_pig.c3d")
    assert out["pelvis"] == "SACR" and out["up_axis"] == 2
    assert "ANK" in out["sides"]["r"]["heel"]  # no heel markers in this Plug-in-Gait file
    # All 5 stored foot strikes are found; of 4 foot offs, the right one at 2.60 s is not: RTOE is
    # missing from 2.52 s to the end of the trial.
    assert out["sides"]["l"]["unmatched_stored"] == 0
    assert out["sides"]["r"]["unmatched_stored"] == 1
    # 50 Hz trial: foot strikes within 2 frames (40 ms), foot offs within 1.5 frames.
    assert out["foot_strike_error_ms"]["n"] == 5 and out["foot_strike_error_ms"]["max_abs"] <= 40.0
    assert out["foot_off_error_ms"]["n"] == 3 and out["foot_off_error_ms"]["max_abs"] <= 30.0


def test_gdi_of_controls_leave_one_subject_out(repo_root) -> None:
    out = gdi_controls_check(repo_root / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv")
    assert out["gdi_all_controls_basis"]["mean"] == pytest.approx(100.0)
    loso = out["gdi_leave_one_subject_out"]
    assert loso["mean"] == pytest.approx(100.0, abs=3.0)
    assert loso["sd"] == pytest.approx(10.0, abs=3.0)
    assert np.isfinite(loso["min"]) and loso["min"] > 70.0


def test_gps_of_controls_against_schwartz2008(repo_root) -> None:
    out = gps_controls_check(
        repo_root / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv",
        repo_root / "data" / "gdi" / "Schwartz2008.json",
    )
    gps = out["overall_gps_deg"]
    assert gps["n"] == 42
    # Baker et al. 2009 give ~5–6° for unimpaired walkers against their own lab's reference; against
    # another lab's normative data (Schwartz 2008) healthy adults sit a little higher: 6.2 ± 1.5°.
    assert 4.5 < gps["mean"] < 7.5
    assert out["overall_gps_against_own_mean_deg"]["mean"] < gps["mean"]


def test_c3d_events_other_vendors(shared_data) -> None:
    # Motion Analysis (60 Hz, VSAC sacrum, R.TO toes, coded events): strikes within 2 frames.
    out = c3d_events_check(shared_data / "c3d" / "motionanalysis_walk1.c3d")
    assert out["pelvis"] == "VSAC"
    assert out["foot_strike_error_ms"]["n"] == 4 and out["foot_strike_error_ms"]["max_abs"] <= 2 * 1000 / 60
    # Qualisys (240 Hz, SACRUM, R_HEEL, repeated labels, no stored events): events are still found.
    q = c3d_events_check(shared_data / "c3d" / "qualisys_walking_hybrid_2.c3d")
    assert q["pelvis"] == "SACRUM" and q["sides"]["r"]["heel"] == "R_HEEL"
    assert len(q["sides"]["r"]["detected_heel_strikes_s"]) >= 2
