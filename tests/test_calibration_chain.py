"""The calibration chain's procedures and refusals (issue 16) against known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.anatomy import AnatomicalCalibration, foot_flat_residual
from gaitsam.calibration.chain import (
    PALPATION_BIAS_STD_M,
    POINTING_STD_M,
    apply_calibration,
    calibrate_unit,
    calibration_uncertainty,
    flat_foot_angles,
    static_unit_poses,
)
from gaitsam.calibration.functional_hjc import FunctionalHipCentre, fit_sphere, sphere_fit_covariance
from gaitsam.calibration.imu_intrinsics import AccelerometerModel, GyroscopeModel, ImuIntrinsics
from gaitsam.calibration.landmarks import Pointing, WandRows, average_pointings, pointings_from_wand
from gaitsam.calibration.uncertainty import calibration_parameters, parameter_names
from gaitsam.calibration.unit_alignment import ImuMarkerAlignment
from gaitsam.conventions import COORDINATE_INDEX
from gaitsam.gait.coverage import band_coverage
from gaitsam.model import LowerLimbModel
from gaitsam.sim.calibration_recordings import landmark_pinpointing, unit_dynamic_recording
from gaitsam.sim.simulate import simulate_session


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(A.T @ B).magnitude()))


@pytest.fixture(scope="module")
def walking():
    """Three seconds of simulated treadmill walking, a recording that is not static."""
    return simulate_session("paper2021", duration=3.0, seed=4)


# ---------------------------------------------------------------------------- refusals
def test_a_walking_trial_is_refused_as_static_bracelet_poses(walking):
    with pytest.raises(CalibrationError, match=r"not a static recording \(a walking trial\?\)"):
        calibrate_unit("heel_r", walking, walking)


def test_a_walking_trial_is_refused_as_the_static_posture(walking):
    with pytest.raises(CalibrationError, match=r"sacrum's IMU was still in \d+ % of the static posture.*walking trial"):
        static_unit_poses(walking, walking.subject)


def test_another_units_imu_is_refused():
    waved = unit_dynamic_recording(seed=3, duration_s=8.0)
    other = unit_dynamic_recording(seed=8, duration_s=8.0)
    ok = ImuMarkerAlignment().estimate(waved.t_imu, waved.gyro, waved.t_camera, waved.w_R_v)
    assert rotation_error_deg(ok.v_R_imu_, waved.v_R_imu) < 0.5
    with pytest.raises(CalibrationError, match="angular velocities disagree"):
        ImuMarkerAlignment().estimate(other.t_imu, other.gyro, waved.t_camera, waved.w_R_v)


def test_alignment_sees_through_a_gyroscope_bias_and_degree_noise():
    """A raw gyroscope (0.05 rad/s bias) and 1° of marker noise per frame, as a 3.6 cm
    ArUco gives at 1.5 m: the 0.25 s mean rates keep the rotation within half a degree."""
    rec = unit_dynamic_recording(seed=5, marker_rotation_noise_deg=1.0, time_offset_s=0.021, duration_s=12.0)
    bias = np.array([0.05, -0.03, 0.04])
    al = ImuMarkerAlignment().estimate(rec.t_imu, rec.gyro + bias, rec.t_camera, rec.w_R_v)
    assert rotation_error_deg(al.v_R_imu_, rec.v_R_imu) < 0.5
    assert abs(al.time_offset_ - 0.021) < 0.002
    np.testing.assert_allclose(al.gyro_bias_, bias, atol=0.01)


def _flipped(w_R_v: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Marker orientations with ``fraction`` of the frames left flipped (turned 40° about a
    horizontal axis, as the other IPPE solution is)."""
    rng = np.random.default_rng(seed)
    out = np.array(w_R_v)
    frames = rng.choice(len(out), round(fraction * len(out)), replace=False)
    out[frames] = out[frames] @ Rotation.from_euler("x", 40, degrees=True).as_matrix()
    return out


def test_a_wave_with_a_few_flipped_marker_poses_is_accepted_and_many_are_refused():
    """Each flipped frame spoils the two 0.25 s rate pairs it ends: 7 % of flipped frames make
    about 14 % of outlier pairs, which the robust fit sees through (refused at 10 % before);
    15 % of them (30 % of the pairs) are refused."""
    rec = unit_dynamic_recording(seed=5, marker_rotation_noise_deg=1.0, duration_s=12.0)
    few = ImuMarkerAlignment().estimate(rec.t_imu, rec.gyro, rec.t_camera, _flipped(rec.w_R_v, 0.07, 1))
    assert 0.10 < few.report_["outlier_pairs"] / few.report_["pairs"] < 0.2
    assert rotation_error_deg(few.v_R_imu_, rec.v_R_imu) < 0.5
    with pytest.raises(CalibrationError, match="outliers"):
        ImuMarkerAlignment().estimate(rec.t_imu, rec.gyro, rec.t_camera, _flipped(rec.w_R_v, 0.15, 1))


# ---------------------------------------------------------------------------- functional hip centre
def _cap(rng, centre, radius, half_angle_deg, n=600, noise=0.0):
    a = np.deg2rad(rng.uniform(-half_angle_deg, half_angle_deg, (n, 2)))
    d = np.column_stack([np.sin(a[:, 1]), -np.cos(a[:, 0]) * np.cos(a[:, 1]), np.sin(a[:, 0]) * np.cos(a[:, 1])])
    return centre + radius * d + rng.normal(0.0, noise, (n, 3))


def test_sphere_fit_is_exact_on_a_cap():
    rng = np.random.default_rng(1)
    centre = np.array([0.07, -0.1, -0.12])
    c, r, res = fit_sphere(_cap(rng, centre, 0.9, 25.0))
    np.testing.assert_allclose(c, centre, atol=1e-9)
    assert r == pytest.approx(0.9, abs=1e-9) and np.max(np.abs(res)) < 1e-9


def test_functional_hip_centre_with_noise_and_a_flip():
    rng = np.random.default_rng(2)
    centre = np.array([0.07, -0.1, -0.12])
    x = _cap(rng, centre, 0.9, 25.0, noise=0.003)
    x[::50] += 0.3  # mismatched flips: far off the sphere
    fit = FunctionalHipCentre().estimate(x)
    # Across the leg the centre is fixed to a millimetre; along it (y) less well.
    assert np.linalg.norm((fit.hip_centre_ - centre)[[0, 2]]) < 0.002
    assert abs(fit.hip_centre_[1] - centre[1]) < 0.01
    assert fit.report_["frames_left_out"] >= 12


def _swing(n=600, duration_s=20.0):
    """A star-like hip movement in time order: flexion ±25° and abduction ±15° at unrelated periods."""
    t = np.linspace(0.0, duration_s, n)
    a, b = np.deg2rad(25.0) * np.sin(2 * np.pi * t / 5.0), np.deg2rad(15.0) * np.sin(2 * np.pi * t / 3.3)
    return np.column_stack([np.sin(a), -np.cos(a) * np.cos(b), np.cos(a) * np.sin(b)])


@pytest.mark.parametrize("smooth", [False, True], ids=["white", "smooth"])
def test_sphere_fit_covariance_matches_the_spread_of_fits(smooth):
    """The fit's covariance against the empirical spread of 200 fits on noisy swings: white noise,
    and smooth noise (an exponential kernel of 15 frames, as soft tissue), 4 mm per axis."""
    rng = np.random.default_rng(5)
    centre, d = np.array([0.05, -0.1, 0.08]), _swing()
    fits, covs, white = [], [], []
    for _ in range(200):
        noise = rng.normal(0.0, 1.0, (d.shape[0] + 60, 3))
        if smooth:
            kernel = np.exp(-np.arange(60) / 15.0)
            noise = np.column_stack([np.convolve(noise[:, j], kernel, "valid")[: d.shape[0]] for j in range(3)])
        x = centre + 0.9 * d + 0.004 * noise[: d.shape[0]] / noise.std()
        c, r, _ = fit_sphere(x)
        fits.append(c)
        covs.append(sphere_fit_covariance(x, c, r)[:3, :3])
        white.append(sphere_fit_covariance(x, c, r, lags=0)[:3, :3])
    empirical, predicted = np.sqrt(np.diag(np.cov(np.array(fits).T))), np.sqrt(np.diag(np.mean(covs, axis=0)))
    # Along the leg (y) the centre is 5-8x less certain than across it; the fit says so.
    assert predicted[1] > 4.0 * max(predicted[0], predicted[2])
    tolerance = 0.12 if not smooth else 0.3  # 200 fits: ±5 % on a std; the smooth case has ~20 samples' worth
    np.testing.assert_allclose(predicted, empirical, rtol=tolerance)
    if smooth:  # σ² (JᵀJ)⁻¹, as if the residuals were white, is several times too small
        assert np.all(np.sqrt(np.diag(np.mean(white, axis=0))) < 0.5 * empirical)


def test_functional_hip_centre_reports_its_covariance():
    rng = np.random.default_rng(6)
    centre = np.array([0.07, -0.1, -0.12])
    fit = FunctionalHipCentre().estimate(centre + 0.9 * _swing() + rng.normal(0.0, 0.003, (600, 3)))
    std = np.asarray(fit.report_["centre_std_mm"])
    assert fit.covariance_.shape == (3, 3) and np.all(np.linalg.eigvalsh(fit.covariance_) > 0)
    assert std[1] > 4.0 * max(std[0], std[2])
    assert np.all(np.abs(1000 * (fit.hip_centre_ - centre)) < 4.0 * std)


def test_functional_hip_centre_refuses_a_small_swing_and_a_bent_knee():
    rng = np.random.default_rng(3)
    centre = np.array([0.07, -0.1, -0.12])
    with pytest.raises(CalibrationError, match="swung only"):
        FunctionalHipCentre().estimate(_cap(rng, centre, 0.9, 5.0))
    # The knee flexing with the hip: the radius shrinks as the leg rises.
    x = _cap(rng, centre, 0.9, 25.0)
    rise = np.clip(x[:, 0] - centre[0], 0.0, None)
    x = centre + (x - centre) * (1.0 - 0.3 * rise / 0.9)[:, None]
    with pytest.raises(CalibrationError, match="does not stay on a sphere"):
        FunctionalHipCentre().estimate(x)


# ---------------------------------------------------------------------------- landmarks
def test_repeated_pointings_are_averaged_with_their_spread():
    rng = np.random.default_rng(4)
    truth = np.array([0.3, 0.9, 0.1])
    pts = [Pointing("asis_r", i, np.nan, truth + rng.normal(0.0, 0.004, 3), 30, 0.0) for i in range(3)]
    positions, report = average_pointings(pts)
    np.testing.assert_allclose(positions["asis_r"], np.mean([p.position for p in pts], axis=0))
    assert report["asis_r"]["pointings"] == 3 and 2.0 < report["asis_r"]["spread_rms_mm"] < 12.0
    pts.append(Pointing("asis_r", 3, np.nan, truth + [0.05, 0.0, 0.0], 30, 0.0))
    with pytest.raises(CalibrationError, match=r"4 pointings of asis_r spread by .* one missed the landmark"):
        average_pointings(pts)


def test_pelvis_pointings_follow_the_sacrum_through_sway():
    """A landmark pointed while the pelvis had moved by 6 mm is carried back with it."""
    reference = np.eye(4)
    moved = np.eye(4)
    moved[:3, 3] = [0.006, 0.0, -0.002]
    p = Pointing("mid_psis", 0, 1.0, np.array([0.1, 0.9, 0.0]) + moved[:3, 3], 30, 0.0)
    positions, _ = average_pointings([p], pose_at=lambda t: moved, reference_pose=reference)
    np.testing.assert_allclose(positions["mid_psis"], [0.1, 0.9, 0.0], atol=1e-12)


def test_wand_flips_are_taken_with_their_other_pose():
    """Two cameras see the wand; one camera's detections are mostly flipped (their main pose
    mirrored), the other's right: each frame's tip comes out at the landmark."""
    rng = np.random.default_rng(5)
    tip = np.array([0.0, -0.25, -0.01])
    landmark = np.array([0.2, 0.8, 0.15])
    n = 30
    R = Rotation.from_euler("xyz", [5, 10, 0], degrees=True).as_matrix()
    good = np.tile(np.eye(4), (2 * n, 1, 1))
    good[:, :3, :3] = R
    good[:, :3, 3] = landmark - R @ tip + rng.normal(0.0, 0.003, (2 * n, 3))
    # Each camera's mirror image is about its own viewing ray: they differ between cameras.
    mirrored = good.copy()
    mirrored[:n, :3, :3] = Rotation.from_euler("y", 40, degrees=True).as_matrix() @ R
    mirrored[n:, :3, :3] = Rotation.from_euler("x", -35, degrees=True).as_matrix() @ R
    flipped = np.zeros(2 * n, dtype=bool)
    flipped[:n] = rng.random(n) < 0.7  # camera 0: 70 % flipped
    main = np.where(flipped[:, None, None], mirrored, good)
    alt = np.where(flipped[:, None, None], good, mirrored)
    rows = WandRows(
        name=np.full(2 * n, "asis_r"),
        pointing=np.zeros(2 * n, dtype=int),
        t=np.arange(2 * n) / 120.0,
        camera=np.array(["cam0"] * n + ["cam1"] * n),
        poses=main,
        alt_poses=alt,
    )
    (p,) = pointings_from_wand(rows, tip)
    assert np.linalg.norm(p.position - landmark) < 0.002


# ---------------------------------------------------------------------------- feet flat
def _standing_flat(model: LowerLimbModel) -> np.ndarray:
    """A standing posture (5° of ankle dorsiflexion or so) with both feet flat."""
    from scipy.optimize import least_squares

    q = np.zeros(18)
    q[:6] = [np.deg2rad(-12.0), np.deg2rad(1.0), np.deg2rad(2.0), 0.2, 0.95, 0.0]
    for side in ("r", "l"):
        q[COORDINATE_INDEX[f"hip_flexion_{side}"]] = np.deg2rad(13.0)
        q[COORDINATE_INDEX[f"knee_angle_{side}"]] = np.deg2rad(-4.0)
        idx = [COORDINATE_INDEX[f"ankle_angle_{side}"], COORDINATE_INDEX[f"subtalar_angle_{side}"]]

        def flat(x, idx=idx, side=side):
            qq = q.copy()
            qq[idx] = x
            return foot_flat_residual(model.segment_pose(qq, f"foot_{side}"), model.subject, side)

        q[idx] = least_squares(flat, np.zeros(2), xtol=1e-14, ftol=1e-14).x
    return q


def test_feet_flat_recovers_the_foot_frames_the_tibia_does_not():
    rec0 = landmark_pinpointing(wand_noise_m=0.0)
    model = LowerLimbModel(rec0.subject)
    q = _standing_flat(model)
    rec = landmark_pinpointing(subject=rec0.subject, q_static=q, wand_noise_m=0.0)
    flat = AnatomicalCalibration(feet_flat=True).calibrate(rec.landmarks, rec.unit_poses).subject_
    tibia = AnatomicalCalibration().calibrate(rec.landmarks, rec.unit_poses).subject_
    for side in ("r", "l"):
        unit = f"heel_{side}"
        truth = rec.subject.units[unit].segment_T_unit
        assert rotation_error_deg(flat.units[unit].segment_T_unit[:3, :3], truth[:3, :3]) < 0.01
        # The tibia's orientation puts the foot off by the static ankle angles.
        static_ankle = np.rad2deg(
            np.hypot(q[COORDINATE_INDEX[f"ankle_angle_{side}"]], q[COORDINATE_INDEX[f"subtalar_angle_{side}"]])
        )
        assert static_ankle > 3.0
        err = rotation_error_deg(tibia.units[unit].segment_T_unit[:3, :3], truth[:3, :3])
        assert err == pytest.approx(static_ankle, abs=0.2)


def test_feet_that_were_not_flat_are_refused():
    rec = landmark_pinpointing(wand_noise_m=0.0)
    lm = dict(rec.landmarks)
    # Malleoli pointed 15 cm behind where they are: the shank would lean back by ~20°, and a
    # foot flat under it would need 29° of dorsiflexion.
    for name in ("lateral_malleolus_r", "medial_malleolus_r"):
        lm[name] = lm[name] + np.array([-0.15, 0.0, 0.0])
    with pytest.raises(CalibrationError, match="the feet were not flat"):
        AnatomicalCalibration(feet_flat=True).calibrate(lm, rec.unit_poses)


# ---------------------------------------------------------------------------- the Monte Carlo's spread
# The covariance calibrate subject writes is only as good as what its Monte Carlo perturbs: with
# noise-free landmarks and unit poses, the spread each prior alone gives is known analytically, and
# the paper's procedure errs by a known amount (the static ankle angles it assumes zero).
NAMES = parameter_names()


@pytest.fixture(scope="module")
def standing():
    rec0 = landmark_pinpointing(wand_noise_m=0.0)
    q = _standing_flat(LowerLimbModel(rec0.subject))
    rec = landmark_pinpointing(subject=rec0.subject, q_static=q, wand_noise_m=0.0)
    return rec, q


def _monte_carlo(rec, *, feet_flat: bool, samples: int):
    cal = AnatomicalCalibration(feet_flat=feet_flat).calibrate(rec.landmarks, rec.unit_poses)
    unc = calibration_uncertainty(
        cal.subject_,
        [(rec.landmarks, {}, rec.unit_poses)],
        None,
        hjc_method="bell",
        feet_flat=feet_flat,
        hip_centres_unit=None,
        samples=samples,
        seed=3,
    )
    return cal, np.asarray(unc["covariance"]["matrix"]), unc


def test_tibia_length_spread_is_the_landmarks_own(standing):
    """The tibia length is |KJC − AJC|, each centre the midpoint of two landmarks whose errors
    are the palpation bias and one pointing (independent, per axis): along the tibia the
    length's error has variance 2 · (σ_b² + σ_p²) / 2 = σ_b² + σ_p², 6.4 mm for 5 and 4 mm."""
    rec, _ = standing
    _, C, _ = _monte_carlo(rec, feet_flat=True, samples=160)
    expected = np.hypot(PALPATION_BIAS_STD_M, POINTING_STD_M)
    for side in ("r", "l"):
        sigma = np.sqrt(C[NAMES.index(f"tibia_length_{side}"), NAMES.index(f"tibia_length_{side}")])
        # 160 samples: the spread is known to 1/sqrt(320) = 6 %.
        assert sigma == pytest.approx(expected, rel=0.15)


def test_the_papers_zero_ankle_assumption_is_in_the_covariance(standing):
    """Standing flat at a few degrees of dorsiflexion, the paper's procedure (the foot frame
    the tibia's) errs on each heel unit's rotation by the static ankle angles, and the
    landmarks' spread does not show it.  The Monte Carlo must: along the actual error's
    direction its σ is at least that error (the error is a bias it draws as ±a)."""
    rec, q = standing
    cal, C, unc = _monte_carlo(rec, feet_flat=False, samples=60)
    error = calibration_parameters(cal.subject_, rec.subject)
    a = flat_foot_angles(cal)
    for side in ("r", "l"):
        true_angles = q[[COORDINATE_INDEX[f"ankle_angle_{side}"], COORDINATE_INDEX[f"subtalar_angle_{side}"]]]
        # The assumption's error is known from the calibration itself, within the landmarks' effect.
        assert np.rad2deg(a[side]) == pytest.approx(np.rad2deg(true_angles), abs=0.5)
        assert np.rad2deg(np.linalg.norm(true_angles)) > 3.0
        idx = [NAMES.index(f"heel_{side}.rotation_{ax}") for ax in "xyz"]
        e = error[idx]
        u = e / np.linalg.norm(e)
        sigma_along = np.sqrt(u @ C[np.ix_(idx, idx)] @ u)
        assert np.linalg.norm(e) > np.deg2rad(3.0)
        assert 0.8 * np.linalg.norm(e) < sigma_along < 2.0 * np.linalg.norm(e)
        assert unc["assumed_zero_ankle_angles_error_deg"][side] == pytest.approx(np.rad2deg(a[side]).tolist())
    # With the feet declared flat there is no such assumption: the heel rotation's σ is the
    # static pose's and the landmarks' only, well below the static ankle angles.
    _, C_flat, unc_flat = _monte_carlo(rec, feet_flat=True, samples=60)
    assert "assumed_zero_ankle_angles_error_deg" not in unc_flat
    i = NAMES.index("heel_r.rotation_z")
    assert np.sqrt(C_flat[i, i]) < 0.3 * np.sqrt(C[i, i])


# ---------------------------------------------------------------------------- applying to a trial
def test_intrinsics_are_applied_once_to_raw_streams(walking):
    model = ImuIntrinsics(
        accelerometer=AccelerometerModel(scale=np.array([1.01, 0.99, 1.0]), bias=np.array([0.1, 0.0, -0.1])),
        gyroscope=GyroscopeModel(bias=np.array([0.01, 0.0, 0.0])),
        unit="sacrum",
    )
    raw = walking.imu["sacrum"]
    session = walking
    session.metadata = {**walking.metadata, "imu_stream": "raw"}
    out = apply_calibration(session, intrinsics={"sacrum": model}, imu_to_camera_offset=0.02)
    np.testing.assert_allclose(out.imu["sacrum"].acc, model.accelerometer.apply(raw.acc))
    assert out.imu_to_camera_offset == 0.02 and out.metadata["imu_stream"] == "calibrated"
    assert out.imu["heel_r"] is walking.imu["heel_r"]
    with pytest.raises(CalibrationError, match="already intrinsically calibrated"):
        apply_calibration(out, intrinsics={"sacrum": model})


# ---------------------------------------------------------------------------- coverage
def test_band_coverage_of_gaussian_errors():
    rng = np.random.default_rng(6)
    t = np.arange(0, 30, 0.01)
    q_ref = np.zeros((t.size, 18))
    std = np.full((t.size, 18), 0.02)
    std[:, 9] = 0.01  # one DoF claims half its real error: overconfident
    q_est = rng.normal(0.0, 0.02, (t.size, 18))
    c = band_coverage(t, q_est, std, t, q_ref)
    assert c["nominal"] == pytest.approx(0.95, abs=1e-6)
    assert c["per_dof"]["pelvis_tilt"] == pytest.approx(0.95, abs=0.015)
    assert c["per_dof"]["knee_angle_r"] == pytest.approx(0.68, abs=0.02)  # P(|z| < 0.98)
    assert c["groups"]["knee"] == pytest.approx((0.68 + 0.95) / 2, abs=0.02)


def test_results_and_report_carry_the_measured_coverage():
    """truth_metrics measures the coverage of the trajectory's bands on the camera clock, and the
    report's table says which groups are overconfident."""
    from types import SimpleNamespace

    from gaitsam.gait.trial import truth_metrics
    from gaitsam.report.coverage import coverage_table
    from gaitsam.session import SessionTruth
    from gaitsam.trajectory import Trajectory

    rng = np.random.default_rng(7)
    offset = 0.015
    t_truth = np.arange(0, 20, 0.01)
    truth = SessionTruth(t=t_truth, q=np.sin(t_truth)[:, None] * np.ones(18), sensors={"imu_to_camera_offset": offset})
    t = t_truth + offset  # the estimate on the camera clock
    sigma = np.full(18, 0.02)
    sigma[9:12] = 0.005  # knee and ankle right claim a quarter of their error
    cov = np.tile(np.diag(sigma**2), (t.size, 1, 1))
    traj = Trajectory(t=t, q=truth.q + rng.normal(0.0, 0.02, truth.q.shape), q_cov=cov, method="batch")
    m = truth_metrics(traj, truth, skip_s=1.0)
    groups = m["band_coverage"]["groups"]
    assert groups["pelvis"] == pytest.approx(0.95, abs=0.02)
    assert groups["knee"] < 0.7
    html = coverage_table({"batch": SimpleNamespace(metrics=m)})
    assert "knee" in html and "overconfident" in html and "95 %" in html
    assert "not recorded" in html  # a run without the calibration stage's report
    applied = {"calibration_uncertainty": {"applied": True}}
    assert "<td>yes</td>" in coverage_table({"batch": SimpleNamespace(metrics=m, diagnostics=applied)})
    refused = {"calibration_uncertainty": {"applied": False, "reason": "no uncertainty recorded"}}
    assert "no: no uncertainty recorded" in coverage_table({"batch": SimpleNamespace(metrics=m, diagnostics=refused)})
    assert coverage_table({"ekf": SimpleNamespace(metrics={})}) == ""


def test_heel_and_toe_landmarks_fix_the_foot_heading():
    """Malleoli palpated 6 mm fore and aft of where they are turn the ankle axis by 10° about
    the vertical; the heel unit's heading follows it, unless the calcaneus and the second
    metatarsal head (20 cm apart) are pointed too."""
    rec0 = landmark_pinpointing(wand_noise_m=0.0)
    model = LowerLimbModel(rec0.subject)
    q = _standing_flat(model)
    rec = landmark_pinpointing(subject=rec0.subject, q_static=q, wand_noise_m=0.0)
    lm = dict(rec.landmarks)
    lm["lateral_malleolus_r"] = lm["lateral_malleolus_r"] + [0.006, 0.0, 0.0]
    lm["medial_malleolus_r"] = lm["medial_malleolus_r"] - [0.006, 0.0, 0.0]
    truth = rec.subject.units["heel_r"].segment_T_unit
    without = AnatomicalCalibration(feet_flat=True).calibrate(lm, rec.unit_poses).subject_
    for side in ("r", "l"):
        lm[f"posterior_calcaneus_{side}"] = model.point_position(q, f"heel_{side}")
        lm[f"second_metatarsal_head_{side}"] = model.point_position(q, f"toe_{side}")
    cal = AnatomicalCalibration(feet_flat=True).calibrate(lm, rec.unit_poses)
    err_without = rotation_error_deg(without.units["heel_r"].segment_T_unit[:3, :3], truth[:3, :3])
    err_with = rotation_error_deg(cal.subject_.units["heel_r"].segment_T_unit[:3, :3], truth[:3, :3])
    assert err_without > 2.0 and err_with < 0.5 * err_without
    assert "calcaneus" in cal.report_["foot_heading"]
    del lm["second_metatarsal_head_l"]
    with pytest.raises(CalibrationError, match="point all four"):
        AnatomicalCalibration(feet_flat=True).calibrate(lm, rec.unit_poses)


def test_the_functional_centres_draw_adds_the_fits_covariance_to_the_systematic_part(standing):
    """Functional hip centres given in the sacrum unit's frame move only by what the Monte Carlo
    draws for them: the systematic HJC_STD_M per axis plus the fit's own covariance (here 20 mm
    along the right leg, nothing on the left)."""
    from gaitsam.calibration.chain import HJC_STD_M

    rec, _ = standing
    S = rec.subject.units["sacrum"].segment_T_unit
    centres = {s: S[:3, :3].T @ (rec.subject.hip_centre(s) - S[:3, 3]) for s in ("r", "l")}
    cal = AnatomicalCalibration(hjc_method="functional", feet_flat=True).calibrate(
        rec.landmarks, rec.unit_poses, hip_centres_unit=centres
    )
    unc = calibration_uncertainty(
        cal.subject_,
        [(rec.landmarks, {}, rec.unit_poses)],
        None,
        hjc_method="functional",
        feet_flat=True,
        hip_centres_unit=centres,
        hip_centre_covariance={"r": np.diag([0.0, 0.020**2, 0.0]), "l": np.zeros((3, 3))},
        samples=120,
        seed=4,
    )
    floor = 1000 * HJC_STD_M["functional"]
    # 120 samples: a spread is known to 1/sqrt(240) = 6.5 %.
    np.testing.assert_allclose(unc["hip_centre_r_std_mm"], [floor, np.hypot(floor, 20.0), floor], rtol=0.2)
    np.testing.assert_allclose(unc["hip_centre_l_std_mm"], [floor] * 3, rtol=0.2)
