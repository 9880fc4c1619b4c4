"""Calibration steps against simulated ground truth and real IMU recordings."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.anatomy import AnatomicalCalibration, hip_joint_centres
from gaitsam.calibration.bracelet import BraceletCalibration
from gaitsam.calibration.imu_intrinsics import ImuIntrinsicCalibration, accelerometer_norm_residuals
from gaitsam.calibration.static import count_distinct_orientations, detect_static_intervals
from gaitsam.calibration.unit_alignment import ImuMarkerAlignment
from gaitsam.conventions import GRAVITY_MAGNITUDE
from gaitsam.model import LowerLimbModel
from gaitsam.sim.calibration_recordings import (
    bell_subject,
    bracelet_static_poses,
    imu_multipose_recording,
    landmark_pinpointing,
    unit_dynamic_recording,
)
from gaitsam.subject import Subject, default_bracelet


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(A.T @ B).magnitude()))


# ---------------------------------------------------------------------------- IMU intrinsics
@pytest.mark.parametrize("seed", [0, 1])
def test_imu_intrinsics_recover_the_error_model(seed):
    rec = imu_multipose_recording(n_poses=12, seed=seed)  # MPU-6050 noise by default
    cal = ImuIntrinsicCalibration().calibrate(rec.t, rec.acc, rec.gyro)
    acc, gyro = cal.accelerometer_, cal.gyroscope_
    assert len(cal.static_intervals_) == 12
    # Scale within 0.2 %, misalignment within 0.1° (the targets).
    assert np.all(np.abs(acc.scale / rec.accelerometer.scale - 1) < 0.002)
    assert np.all(np.abs(gyro.scale / rec.gyroscope.scale - 1) < 0.002)
    assert np.all(np.rad2deg(np.abs(acc.misalignment - rec.accelerometer.misalignment)) < 0.1)
    assert np.all(np.rad2deg(np.abs(gyro.misalignment - rec.gyroscope.misalignment)) < 0.1)
    np.testing.assert_allclose(acc.bias, rec.accelerometer.bias, atol=0.01)
    np.testing.assert_allclose(gyro.bias, rec.gyroscope.bias, atol=np.deg2rad(0.01))
    # The |g| residual drops from tens of mg to well under one.
    assert cal.report_["gravity_norm_rms_before_mg"] > 5.0
    assert cal.report_["gravity_norm_rms_after_mg"] < 0.5


def test_too_few_orientations_are_refused():
    rec = imu_multipose_recording(n_poses=6, seed=3)
    with pytest.raises(CalibrationError, match="at least 9"):
        ImuIntrinsicCalibration().calibrate(rec.t, rec.acc, rec.gyro)


def test_poses_that_are_all_alike_are_refused():
    rng = np.random.default_rng(0)
    t = np.arange(0, 40, 0.01)
    acc = np.tile([0.1, 9.8, 0.2], (t.size, 1)) + rng.normal(0, 0.03, (t.size, 3))
    gyro = rng.normal(0, 0.001, (t.size, 3))
    # Twelve "poses" that are the same orientation: short shakes in between.
    for k in range(1, 12):
        acc[k * 330 : k * 330 + 50] += rng.normal(0, 2.0, (50, 3))
    with pytest.raises(CalibrationError, match="distinct static orientation"):
        ImuIntrinsicCalibration().calibrate(t, acc, gyro)


def test_static_detector_finds_the_simulated_poses():
    rec = imu_multipose_recording(n_poses=10, seed=5, static_s=2.0)
    intervals = detect_static_intervals(rec.t, rec.acc, rec.gyro, initial_static_s=2.0)
    assert len(intervals) == 10
    assert count_distinct_orientations(np.array([iv.acc_mean for iv in intervals])) == 10


def test_static_detection_and_norm_on_real_foot_imu(shared_data):
    """gaitmap's foot IMUs (204.8 Hz, m/s²) stand still before and after the walk."""
    path = shared_data / "imu" / "gaitmap_example" / "imu_sample_not_rotated.csv"
    data = np.genfromtxt(path, delimiter=",", skip_header=2)
    t = data[:, 0] / 204.8
    for acc_cols, gyro_cols in (((1, 2, 3), (4, 5, 6)), ((7, 8, 9), (10, 11, 12))):
        acc = data[:, acc_cols]
        gyro = np.deg2rad(data[:, gyro_cols])
        intervals = detect_static_intervals(t, acc, gyro, initial_static_s=1.0, min_duration_s=0.3)
        assert len(intervals) == 2  # standing before and after the walk, nothing during it
        assert intervals[0].t_start < 0.5 and intervals[1].t_stop > t[-1] - 0.5
        residual_mg = 1000 * accelerometer_norm_residuals(intervals) / GRAVITY_MAGNITUDE
        # The factory calibration is good to a few mg, as a consumer IMU should be.
        assert np.all(np.abs(residual_mg) < 5.0)
        # Standing gives one orientation only: the 9-parameter model is refused, saying why.
        with pytest.raises(CalibrationError, match="only 1 distinct static orientation"):
            ImuIntrinsicCalibration(initial_static_s=1.0, min_static_s=0.3).calibrate(t, acc, gyro)


def test_static_detection_on_real_three_imu_recording(shared_data):
    """Voisard et al.'s Xsens units (AGPL data, read in place, never copied) stand still
    for ~3 s before and ~2 s after the walk and U-turn."""
    folder = shared_data / "imu" / "voisard_3imu" / "GaitData"
    for unit in ("lb", "lf", "rf"):
        data = np.genfromtxt(folder / f"1-1_{unit}.txt", delimiter="\t", skip_header=2)
        t = np.arange(data.shape[0]) / 100.0
        intervals = detect_static_intervals(t, data[:, 1:4], data[:, 4:7], initial_static_s=1.0, min_duration_s=1.0)
        assert len(intervals) == 2
        assert intervals[0].t_start < 0.5 and intervals[0].duration > 2.5
        residual_mg = 1000 * accelerometer_norm_residuals(intervals) / GRAVITY_MAGNITUDE
        # These units read |g| up to ~50 mg high (a per-unit scale error), consistently in
        # both standing phases: what an intrinsic calibration would remove.
        assert np.all(np.abs(residual_mg) < 60.0)
        assert abs(residual_mg[0] - residual_mg[1]) < 1.5


# ---------------------------------------------------------------------------- IMU-to-marker
@pytest.mark.parametrize("seed", [0, 1])
def test_imu_to_marker_rotation_and_time_offset(seed):
    rec = unit_dynamic_recording(seed=seed, time_offset_s=0.0137 + 0.01 * seed)
    al = ImuMarkerAlignment().estimate(rec.t_imu, rec.gyro, rec.t_camera, rec.w_R_v)
    assert rotation_error_deg(al.v_R_imu_, rec.v_R_imu) < 0.5
    assert abs(al.time_offset_ - rec.time_offset) < 0.002
    assert al.report_["angular_velocity_residual_rms_rad_s"] < 2.0


def test_a_motionless_recording_is_refused():
    t_cam = np.arange(0, 10, 1 / 60)
    R = np.repeat(np.eye(3)[None], t_cam.size, axis=0)
    t_imu = np.arange(0, 10, 0.01)
    with pytest.raises(CalibrationError, match="barely turned"):
        ImuMarkerAlignment().estimate(t_imu, np.zeros((t_imu.size, 3)), t_cam, R)


# ---------------------------------------------------------------------------- bracelet
@pytest.mark.parametrize("seed", [0, 2])
def test_bracelet_transforms_from_fifty_poses(seed):
    left, right = default_bracelet()
    c, l, r = bracelet_static_poses(unit_T_left=left, unit_T_right=right, n_poses=50, seed=seed, flipped=(4, 30))
    cal = BraceletCalibration().estimate(c, l, r)
    for est, truth in ((cal.unit_T_left_, left), (cal.unit_T_right_, right)):
        assert 1000 * np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 1.0
        assert rotation_error_deg(est[:3, :3], truth[:3, :3]) < 0.3
    assert cal.flagged_["left"] == [4, 30] and cal.flagged_["right"] == []


def test_bracelet_needs_enough_poses():
    left, right = default_bracelet()
    c, l, r = bracelet_static_poses(unit_T_left=left, unit_T_right=right, n_poses=5)
    with pytest.raises(CalibrationError, match="at least 10"):
        BraceletCalibration().estimate(c, l, r)


# ---------------------------------------------------------------------------- anatomy
def test_anatomy_is_exact_without_landmark_noise():
    rec = landmark_pinpointing(wand_noise_m=0.0)
    cal = AnatomicalCalibration().calibrate(rec.landmarks, rec.unit_poses)
    s, truth = cal.subject_, rec.subject
    for side in ("r", "l"):
        np.testing.assert_allclose(s.hip_centre(side), truth.hip_centre(side), atol=1e-9)
        assert s.femur_length(side) == pytest.approx(truth.femur_length(side), abs=1e-9)
        assert s.tibia_length(side) == pytest.approx(truth.tibia_length(side), abs=1e-9)
    # The units sit where the static posture saw them, whatever the ankle convention.
    model = LowerLimbModel(s)
    for unit, T in rec.unit_poses.items():
        np.testing.assert_allclose(model.unit_pose(cal.q_static_, unit), T, atol=1e-6)
    # Pelvis, hip and knee angles of the static posture are recovered; the ankle is
    # zero by the documented foot-frame choice.
    np.testing.assert_allclose(cal.q_static_[:10], rec.q_static[:10], atol=1e-6)
    np.testing.assert_allclose(cal.q_static_[10:12], 0.0, atol=1e-6)


def test_segment_lengths_within_the_propagated_landmark_noise():
    """With 2 mm wand noise per landmark, a knee centre (mean of two points) carries
    2/√2 mm per axis and the hip centre (Bell, from three pelvic points) about as much,
    so a femur length has σ ≈ 2 mm; we check the bias and spread over 20 trials."""
    errors = []
    for seed in range(20):
        rec = landmark_pinpointing(wand_noise_m=0.002, seed=seed)
        s = AnatomicalCalibration().calibrate(rec.landmarks, rec.unit_poses).subject_
        errors.append([s.femur_length_r - rec.subject.femur_length_r, s.tibia_length_r - rec.subject.tibia_length_r])
    errors = 1000 * np.array(errors)
    assert np.all(np.abs(errors.mean(axis=0)) < 1.5)  # mm
    assert np.all(errors.std(axis=0) < 3.0)
    assert np.all(np.abs(errors) < 9.0)  # 3σ for σ ≈ 2–3 mm


def test_harrington_alternative():
    pw, pd = 0.25, 0.17
    base = Subject()
    d = base.to_dict()
    hjc = hip_joint_centres(pw, pd, "harrington")
    d["skeleton"]["hip_centre_r"], d["skeleton"]["hip_centre_l"] = hjc["r"].tolist(), hjc["l"].tolist()
    truth = Subject.from_dict(d)
    rec = landmark_pinpointing(subject=truth, pelvis_width=pw, pelvis_depth=pd, wand_noise_m=0.0)
    s = AnatomicalCalibration(hjc_method="harrington").calibrate(rec.landmarks, rec.unit_poses).subject_
    np.testing.assert_allclose(s.hip_centre_r, hjc["r"], atol=1e-9)
    bell = AnatomicalCalibration(hjc_method="bell").calibrate(rec.landmarks, rec.unit_poses).subject_
    assert np.linalg.norm(bell.hip_centre_r - hjc["r"]) > 0.005  # the two regressions differ


def test_missing_landmark_is_named():
    rec = landmark_pinpointing()
    del rec.landmarks["medial_malleolus_l"]
    with pytest.raises(CalibrationError, match="medial_malleolus_l"):
        AnatomicalCalibration().calibrate(rec.landmarks, rec.unit_poses)


def test_swapped_asis_are_detected():
    rec = landmark_pinpointing()
    lm = dict(rec.landmarks)
    lm["asis_r"], lm["asis_l"] = lm["asis_l"], lm["asis_r"]
    with pytest.raises(CalibrationError, match="swapped"):
        AnatomicalCalibration().calibrate(lm, rec.unit_poses)


def test_swapped_epicondyles_are_detected():
    rec = landmark_pinpointing()
    lm = dict(rec.landmarks)
    lm["lateral_epicondyle_r"], lm["medial_epicondyle_r"] = lm["medial_epicondyle_r"], lm["lateral_epicondyle_r"]
    with pytest.raises(CalibrationError, match="epicondyles"):
        AnatomicalCalibration().calibrate(lm, rec.unit_poses)


def test_whole_legs_swapped_are_detected():
    rec = landmark_pinpointing()
    lm = dict(rec.landmarks)
    for a in ("lateral_epicondyle", "medial_epicondyle", "lateral_malleolus", "medial_malleolus"):
        lm[f"{a}_r"], lm[f"{a}_l"] = lm[f"{a}_l"], lm[f"{a}_r"]
    with pytest.raises(CalibrationError, match=r"swapped|wrong sides"):
        AnatomicalCalibration().calibrate(lm, rec.unit_poses)


def test_bell_subject_matches_the_regression():
    s = bell_subject(pelvis_width=0.22)
    np.testing.assert_allclose(s.hip_centre_l, [-0.19 * 0.22, -0.30 * 0.22, -0.36 * 0.22])


# ---------------------------------------------------------------------------- CLI
def write_imu_csv(path, t, acc, gyro):
    rows = ["t,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z"]
    rows += [",".join(repr(float(v)) for v in (ti, *a, *g)) for ti, a, g in zip(t, acc, gyro)]
    path.write_text("\n".join(rows) + "\n")


def test_cli_imu_writes_quality_and_refuses_bad_input(tmp_path, capsys):
    from gaitsam.cli import main

    rec = imu_multipose_recording(n_poses=12, seed=0)
    csv = tmp_path / "imu.csv"
    write_imu_csv(csv, rec.t, rec.acc, rec.gyro)
    out = tmp_path / "imu.toml"
    assert main(["calibrate", "imu", str(csv), "--out", str(out)]) == 0
    doc = tomllib.loads(out.read_text())
    assert doc["quality"]["static_intervals"] == 12
    np.testing.assert_allclose(doc["accelerometer"]["scale"], rec.accelerometer.scale, rtol=0.002)

    few = imu_multipose_recording(n_poses=5, seed=0)
    write_imu_csv(csv, few.t, few.acc, few.gyro)
    refused = tmp_path / "refused.toml"
    assert main(["calibrate", "imu", str(csv), "--out", str(refused)]) == 2
    assert "at least 9" in capsys.readouterr().err
    assert not refused.exists()


def test_cli_subject_from_landmarks_and_static_session(tmp_path):
    from gaitsam.cli import main
    from gaitsam.conventions import pose_to_position_quat
    from gaitsam.session import ImuStream, MarkerObservations, Session

    rec = landmark_pinpointing(wand_noise_m=0.0)
    lm_csv = tmp_path / "landmarks.csv"
    lm_csv.write_text(
        "name,x,y,z\n"
        + "\n".join(f"{k},{float(v[0])!r},{float(v[1])!r},{float(v[2])!r}" for k, v in rec.landmarks.items())
    )
    # A static session: 2.5 s of each unit's central marker at its static pose.
    rows = {k: [] for k in ("t", "frame", "camera", "unit", "role", "marker_id", "position", "quaternion")}
    template = Subject()
    for f in range(150):
        for unit, T in rec.unit_poses.items():
            p, q = pose_to_position_quat(T)
            for key, val in (("t", f / 60), ("frame", f), ("camera", "cam0"), ("unit", unit), ("role", "central")):
                rows[key].append(val)
            rows["marker_id"].append(template.units[unit].marker_ids["central"])
            rows["position"].append(p)
            rows["quaternion"].append(q)
    markers = MarkerObservations(**{k: np.array(v) for k, v in rows.items()})
    t = np.arange(0, 0.5, 0.01)
    imu = {u: ImuStream(t, np.tile([0, 9.81, 0], (t.size, 1)), np.zeros((t.size, 3))) for u in rec.unit_poses}
    session = Session(imu=imu, markers=markers, subject=template, metadata={"name": "static01"})
    session.save(tmp_path / "static")
    out = tmp_path / "subject.toml"
    assert (
        main(
            [
                "calibrate",
                "subject",
                "--landmarks",
                str(lm_csv),
                "--static",
                str(tmp_path / "static"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    s = Subject.load(out)
    assert s.femur_length_r == pytest.approx(rec.subject.femur_length_r, abs=1e-6)
    assert "calibration" in tomllib.loads(out.read_text())


def _observations(poses_by_role: dict[str, np.ndarray], t: np.ndarray, unit: str, subject: Subject):
    from gaitsam.conventions import pose_to_position_quat
    from gaitsam.session import MarkerObservations

    cols = {k: [] for k in ("t", "frame", "camera", "unit", "role", "marker_id", "position", "quaternion")}
    for k, tk in enumerate(t):
        for role, poses in poses_by_role.items():
            p, q = pose_to_position_quat(poses[k])
            cols["t"].append(tk)
            cols["frame"].append(k)
            cols["camera"].append("cam0")
            cols["unit"].append(unit)
            cols["role"].append(role)
            cols["marker_id"].append(subject.units[unit].marker_ids[role])
            cols["position"].append(p)
            cols["quaternion"].append(q)
    return MarkerObservations(**{k: np.array(v) for k, v in cols.items()})


def test_cli_unit_calibration_end_to_end(tmp_path):
    from gaitsam.cli import main
    from gaitsam.session import ImuStream, MarkerObservations, Session

    subject = Subject()
    unit = "heel_r"
    dyn = unit_dynamic_recording(seed=4, time_offset_s=0.031)
    w_T_v = np.repeat(np.eye(4)[None], dyn.t_camera.size, axis=0)
    w_T_v[:, :3, :3] = dyn.w_R_v
    w_T_v[:, :3, 3] = [0.2, 0.3, 0.1]
    imu = {
        u: ImuStream(dyn.t_imu, np.tile([0.0, 9.81, 0.0], (dyn.t_imu.size, 1)), dyn.gyro if u == unit else 0 * dyn.gyro)
        for u in subject.units
    }
    Session(imu=imu, markers=_observations({"central": w_T_v}, dyn.t_camera, unit, subject), subject=subject).save(
        tmp_path / "dynamic"
    )
    left, right = default_bracelet(side_angle_deg=35.0, side_offset=0.033)
    c, l, r = bracelet_static_poses(unit_T_left=left, unit_T_right=right, n_poses=20, seed=1)
    # Each static pose held for a second (60 frames); the unit jumps between them.
    hold = 60
    c, l, r = (np.repeat(x, hold, axis=0) for x in (c, l, r))
    t_static = np.arange(c.shape[0]) / 60.0
    static_markers = _observations({"central": c, "left": l, "right": r}, t_static, unit, subject)
    n = t_static.size
    imu_static = {u: ImuStream(t_static, np.tile([0.0, 9.81, 0.0], (n, 1)), np.zeros((n, 3))) for u in subject.units}
    assert isinstance(static_markers, MarkerObservations)
    Session(imu=imu_static, markers=static_markers, subject=subject).save(tmp_path / "static")
    out = tmp_path / "unit.toml"
    code = main(
        [
            "calibrate",
            "unit",
            "--unit",
            unit,
            "--dynamic",
            str(tmp_path / "dynamic"),
            "--static",
            str(tmp_path / "static"),
            "--out",
            str(out),
        ]
    )
    assert code == 0
    doc = tomllib.loads(out.read_text())
    assert doc["imu_to_camera_offset_s"] == pytest.approx(0.031, abs=0.002)
    from gaitsam.conventions import pose_from_position_quat

    T_imu = pose_from_position_quat(doc["unit_T_imu"]["position"], doc["unit_T_imu"]["quaternion"])
    assert rotation_error_deg(T_imu[:3, :3], dyn.v_R_imu) < 0.5
    T_left = pose_from_position_quat(doc["unit_T_left"]["position"], doc["unit_T_left"]["quaternion"])
    assert 1000 * np.linalg.norm(T_left[:3, 3] - left[:3, 3]) < 1.0
