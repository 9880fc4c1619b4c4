"""Each noise source of the simulator, switched on alone from ``ideal``, is measured
back at its configured level."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gaitsam.conventions import DEG2RAD, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.sim import Simulator, load_preset, simulate_session, true_marker_poses
from gaitsam.sim.anthropometry import AnthropometryConfig, CalibrationErrorConfig, calibrated_subject, sample_subject
from gaitsam.sim.config import SimConfig
from gaitsam.sim.sensors import unit_poses

IDEAL = load_preset("ideal")


def with_(config: SimConfig, section: str, **values) -> SimConfig:
    """``config`` with some fields of one section replaced (``imu.gyroscope`` style paths)."""
    if "." in section:
        outer, inner = section.split(".")
        sub = getattr(config, outer)
        return dataclasses.replace(
            config, **{outer: dataclasses.replace(sub, **{inner: dataclasses.replace(getattr(sub, inner), **values)})}
        )
    return dataclasses.replace(config, **{section: dataclasses.replace(getattr(config, section), **values)})


def imu_error(session, unit: str, label: str) -> np.ndarray:
    stream = session.imu[unit]
    measured = stream.gyro if label == "gyro" else stream.acc
    return measured - session.truth.sensors[f"{unit}__{label}"]


@pytest.mark.parametrize(("label", "density"), [("gyro", 2e-3), ("acc", 4e-3)])
def test_white_noise_alone_is_measured_back(label, density):
    sensor = "imu.gyroscope" if label == "gyro" else "imu.accelerometer"
    session = simulate_session(with_(IDEAL, sensor, noise_density=density), duration=3.0, seed=4)
    expected = density * np.sqrt(IDEAL.imu.rate_hz)  # σ_d = σ_c √f_s
    for unit in UNIT_NAMES:
        e = imu_error(session, unit, label)
        assert np.std(e) == pytest.approx(expected, rel=0.05)
        assert abs(np.mean(e)) < 4 * expected / np.sqrt(e.size)
        # The other sensor stays exact.
        other = imu_error(session, unit, "acc" if label == "gyro" else "gyro")
        assert np.abs(other).max() < 1e-9


def test_bias_random_walk_alone_has_the_configured_increments():
    walk = 1e-3
    session = simulate_session(with_(IDEAL, "imu.gyroscope", bias_walk=walk), duration=3.0, seed=4)
    for unit in UNIT_NAMES:
        steps = np.diff(imu_error(session, unit, "gyro"), axis=0)
        assert np.std(steps) == pytest.approx(walk * np.sqrt(1.0 / IDEAL.imu.rate_hz), rel=0.05)


def test_raw_stream_holds_bias_scale_and_misalignment_and_calibration_removes_them():
    config = with_(IDEAL, "imu.accelerometer", bias_std=0.3, scale_std=0.02, misalignment_std_deg=1.0)
    session = simulate_session(config, duration=3.0, seed=4)
    s = session.truth.sensors
    for unit in UNIT_NAMES:
        x = s[f"{unit}__acc"]
        M, b = s[f"{unit}__acc_M"], s[f"{unit}__acc_b"]
        np.testing.assert_allclose(s[f"{unit}__acc_raw"], x @ M.T + b, atol=1e-12)
        assert np.abs(np.diag(M) - 1.0).max() > 1e-3 and np.abs(np.triu(M, 1)).max() > 1e-3
        assert np.all(np.tril(M, -1) == 0.0)  # Tedaldi's upper-triangular misalignment
        # A perfect intrinsic calibration gives the true signal back.
        np.testing.assert_allclose(session.imu[unit].acc, x, atol=1e-10)


def test_calibration_residuals_leave_a_constant_bias_in_the_calibrated_stream():
    config = with_(IDEAL, "imu.gyroscope", bias_std=0.05, calibration_bias_residual=0.01)
    session = simulate_session(config, duration=3.0, seed=4)
    offsets = []
    for unit in UNIT_NAMES:
        e = imu_error(session, unit, "gyro")
        assert np.ptp(e, axis=0).max() < 1e-12  # constant
        s = session.truth.sensors
        np.testing.assert_allclose(e[0], s[f"{unit}__gyro_b"] - s[f"{unit}__gyro_b_calibrated"], atol=1e-12)
        offsets.append(e[0])
    assert 0.002 < np.std(offsets) < 0.03


def test_saturation_clips_at_the_range():
    limit = 3.0  # rad/s: the heels exceed it in swing
    session = simulate_session(with_(IDEAL, "imu.gyroscope", range=limit), duration=3.0, seed=4)
    s = session.truth.sensors
    raw = s["heel_r__gyro_raw"]
    assert np.abs(raw).max() == pytest.approx(limit)
    saturated = s["heel_r__gyro_saturated"]
    np.testing.assert_array_equal(saturated, np.abs(s["heel_r__gyro"]) > limit)
    assert 0.0 < saturated.mean() < 0.5
    np.testing.assert_allclose(raw[~saturated], s["heel_r__gyro"][~saturated], atol=1e-12)


def test_quantisation_step_is_the_lsb():
    rng_range, bits = 20.0, 12
    session = simulate_session(with_(IDEAL, "imu.accelerometer", range=rng_range, bits=bits), duration=2.0, seed=4)
    lsb = 2 * rng_range / 2**bits
    raw = session.truth.sensors["sacrum__acc_raw"]
    np.testing.assert_allclose(raw / lsb, np.round(raw / lsb), atol=1e-9)
    assert np.abs(raw - session.truth.sensors["sacrum__acc"]).max() <= lsb / 2 + 1e-12


def test_random_misses_alone_set_the_visibility_rate():
    p = 0.2
    ideal = simulate_session(IDEAL, duration=4.0, seed=4)
    missed = simulate_session(with_(IDEAL, "markers", miss_probability=p), duration=4.0, seed=4)
    rate = len(missed.markers) / len(ideal.markers)
    assert rate == pytest.approx(1 - p, abs=0.015)


def test_dropped_frames_alone():
    p = 0.1
    session = simulate_session(with_(IDEAL, "markers", drop_probability=p), duration=5.0, seed=4)
    for cam in session.markers.camera_names():
        frames = session.truth.sensors[f"camera__{cam}__frame"]
        assert 1 - frames.size / 300 == pytest.approx(p, abs=0.04)
        assert np.array_equal(np.unique(session.markers.for_camera(cam).frame), frames)


def test_clock_offset_and_timestamp_jitter():
    offset, jitter = 0.02, 0.002
    config = with_(with_(IDEAL, "clock", imu_to_camera_offset=offset), "markers", timestamp_jitter_std=jitter)
    session = simulate_session(config, duration=5.0, seed=4)
    assert session.imu_to_camera_offset == pytest.approx(offset)
    assert session.truth.sensors["imu_to_camera_offset"] == pytest.approx(offset)
    for cam in session.markers.camera_names():
        frames = session.truth.sensors[f"camera__{cam}__frame"]
        t_true = session.truth.sensors[f"camera__{cam}__t_true"]
        obs = session.markers.for_camera(cam)
        recorded = dict(zip(obs.frame.tolist(), obs.t.tolist()))
        delay = np.array([recorded[f] - t for f, t in zip(frames.tolist(), t_true) if f in recorded]) - offset
        assert np.mean(delay) == pytest.approx(0.0, abs=3 * jitter / np.sqrt(delay.size))
        assert np.std(delay) == pytest.approx(jitter, rel=0.15)
    # The IMU clock is the truth's clock.
    np.testing.assert_array_equal(session.imu["sacrum"].t, session.truth.t)


def test_corner_noise_alone_is_measured_back_and_grows_with_obliquity():
    sigma = 0.5
    for gain in (0.0, 2.0):
        config = with_(IDEAL, "markers", corner_noise_px=sigma, obliquity_noise_gain=gain)
        session = Simulator(config, seed=4).simulate(2.5)
        obs = session.markers
        s = session.truth.sensors
        err, cos_view = [], []
        for cam in obs.camera_names():
            K = s[f"camera__{cam}__camera_matrix"]
            c_T_w = np.linalg.inv(s[f"camera__{cam}__w_T_camera"])
            rows = obs.camera == cam
            c_T_m = c_T_w @ true_marker_poses(session)[rows]
            h = 0.5 * session.subject.units["sacrum"].marker_size
            corners = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
            pc = np.einsum("nij,kj->nki", c_T_m[:, :3, :3], corners) + c_T_m[:, None, :3, 3]
            uv = pc @ K.T
            uv = uv[..., :2] / uv[..., 2:]
            err.append(obs.corners[rows] - uv)
            to_cam = -c_T_m[:, :3, 3]
            cos_view.append(np.einsum("ni,ni->n", c_T_m[:, :3, 2], to_cam) / np.linalg.norm(to_cam, axis=1))
        err, cos_view = np.concatenate(err), np.concatenate(cos_view)
        expected = sigma * (1 + gain * (1 / cos_view - 1))
        normalised = err / expected[:, None, None]
        assert np.std(normalised) == pytest.approx(1.0, rel=0.03)
        if gain == 0.0:
            assert np.std(err) == pytest.approx(sigma, rel=0.03)
        else:
            oblique = cos_view < np.cos(np.deg2rad(45))
            assert np.std(err[oblique]) > 1.3 * np.std(err[~oblique])


def test_pose_depth_noise_grows_with_distance():
    config = with_(IDEAL, "markers", corner_noise_px=0.3)
    near = dataclasses.replace(config.cameras[0], name="near", position=[-1.5, 0.9, -0.35], look_at=[0.0, 0.9, 0.0])
    far = dataclasses.replace(config.cameras[0], name="far", position=[-3.0, 0.9, -0.35], look_at=[0.0, 0.9, 0.0])
    session = simulate_session(dataclasses.replace(config, cameras=[near, far]), duration=3.0, seed=4)
    obs, s = session.markers, session.truth.sensors
    ok = ~s["markers__flipped"] & (obs.unit == "sacrum")
    depth_error = {}
    for cam in ("near", "far"):
        rows = ok & (obs.camera == cam)
        depth_error[cam] = np.std(obs.position[rows, 0] - true_marker_poses(session)[rows, 0, 3])
    # ArUco depth noise ∝ distance² / (focal · size): (3.0 / 1.5)² = 4, up to the viewing angles.
    assert 2.5 < depth_error["far"] / depth_error["near"] < 6.0


def test_extra_flips_alone_swap_the_two_ippe_solutions():
    p = 0.1
    session = simulate_session(with_(IDEAL, "markers", flip_probability=p), duration=4.0, seed=4)
    s, obs = session.truth.sensors, session.markers
    flipped = s["markers__flipped"]
    assert flipped.mean() == pytest.approx(p, abs=0.01)
    # A flipped row reports the mirrored pose; its alternative is the exact truth.
    np.testing.assert_allclose(obs.alt_position[flipped], true_marker_poses(session)[flipped, :3, 3], atol=1e-6)
    np.testing.assert_allclose(obs.position[~flipped], true_marker_poses(session)[~flipped, :3, 3], atol=1e-12)
    normal = obs.poses()[:, :3, 2]
    true_normal = true_marker_poses(session)[:, :3, 2]
    angle = np.arccos(np.clip(np.sum(normal * true_normal, axis=1), -1, 1))
    assert np.all(angle[flipped] > 1e-4)


def test_view_angle_limit_hides_markers_facing_away():
    limit = 50.0
    session = simulate_session(with_(IDEAL, "markers", max_view_angle_deg=limit), duration=3.0, seed=4)
    obs, s = session.markers, session.truth.sensors
    for cam in obs.camera_names():
        rows = obs.camera == cam
        W = true_marker_poses(session)[rows]
        to_cam = s[f"camera__{cam}__w_T_camera"][:3, 3] - W[:, :3, 3]
        cos_view = np.einsum("ni,ni->n", W[:, :3, 2], to_cam) / np.linalg.norm(to_cam, axis=1)
        assert np.all(cos_view > np.cos(np.deg2rad(limit)))
    ideal = simulate_session(IDEAL, duration=3.0, seed=4)
    assert len(obs.for_unit("heel_r")) < 0.95 * len(ideal.markers.for_unit("heel_r"))
    # The sacrum's central marker faces the cameras all the time (its side markers, turned
    # 40° outwards on the bracelet, do not).
    sacrum, ideal_sacrum = obs.for_unit("sacrum"), ideal.markers.for_unit("sacrum")
    assert np.sum(sacrum.role == "central") == np.sum(ideal_sacrum.role == "central")


def test_soft_tissue_artefact_alone_has_the_configured_size():
    trans, rot_deg = 0.004, 2.0
    config = with_(IDEAL, "sta", heel_translation_rms=trans, heel_rotation_rms_deg=rot_deg)
    session = Simulator(config, seed=4).simulate(8.0)
    model = LowerLimbModel(session.truth.subject)
    t, Q = session.truth.t, session.truth.q
    for unit in ("heel_r", "heel_l"):
        rigid = unit_poses(model, unit, t, Q)
        actual = session.truth.sensors[f"{unit}__w_T_unit"]
        rel = np.linalg.inv(rigid) @ actual
        d = rel[:, :3, 3]
        assert np.sqrt(np.mean(d**2)) == pytest.approx(trans, rel=0.35)
        angle = np.arccos(np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
        assert np.sqrt(np.mean(angle**2)) / np.sqrt(3) == pytest.approx(rot_deg * DEG2RAD, rel=0.35)
        # Smooth and joint-correlated, not white: consecutive samples nearly equal.
        assert np.std(np.diff(d, axis=0)) < 0.1 * np.std(d)
    # The sacrum has no artefact configured.
    rigid = unit_poses(model, "sacrum", t, Q)
    np.testing.assert_allclose(session.truth.sensors["sacrum__w_T_unit"], rigid, atol=1e-12)


def test_imu_signals_follow_the_artefact_perturbed_unit():
    """With STA on, the true IMU signals are the derivatives of the perturbed IMU pose."""
    config = with_(IDEAL, "sta", heel_translation_rms=0.004, heel_rotation_rms_deg=2.0)
    config = dataclasses.replace(config, imu=dataclasses.replace(config.imu, rate_hz=1000.0))
    session = simulate_session(config, duration=1.0, seed=4)
    s = session.truth.sensors
    dt = 1e-3
    T = s["heel_r__w_T_imu"]
    P, R = T[:, :3, 3], T[:, :3, :3]
    acc = (P[2:] - 2 * P[1:-1] + P[:-2]) / dt**2
    f_fd = np.einsum("nji,nj->ni", R[1:-1], acc - np.array([0.0, -9.81, 0.0]))
    Om = np.einsum("nji,njk->nik", R[1:-1], (R[2:] - R[:-2]) / (2 * dt))
    w_fd = np.stack([Om[:, 2, 1], Om[:, 0, 2], Om[:, 1, 0]], axis=1)
    scale_f = np.abs(s["heel_r__acc"]).max()
    scale_w = np.abs(s["heel_r__gyro"]).max()
    assert np.abs(f_fd - s["heel_r__acc"][1:-1]).max() < 2e-3 * scale_f
    assert np.abs(w_fd - s["heel_r__gyro"][1:-1]).max() < 2e-3 * scale_w
    np.testing.assert_allclose(session.imu["heel_r"].gyro, s["heel_r__gyro"], atol=1e-12)


def test_calibration_errors_are_drawn_at_the_configured_level():
    errors = CalibrationErrorConfig(segment_length_std=0.005, joint_centre_std=0.01, unit_rotation_std_deg=2.0)
    rng = np.random.default_rng(0)
    truth = sample_subject(AnthropometryConfig(), rng)
    lengths, centres, angles = [], [], []
    for _ in range(300):
        est = calibrated_subject(truth, errors, rng)
        # The femur length error is the vertical hip-centre error plus the knee midpoint error.
        d_hjc = est.hip_centre_r - truth.hip_centre_r
        lengths.append(est.femur_length_r - truth.femur_length_r - d_hjc[1])
        lengths.append(est.tibia_length_l - truth.tibia_length_l)
        centres.append(est.hip_centre_l - truth.hip_centre_l)
        dR = truth.units["heel_r"].segment_T_unit[:3, :3].T @ est.units["heel_r"].segment_T_unit[:3, :3]
        angles.append(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        assert np.array_equal(est.units["sacrum"].unit_T_left, truth.units["sacrum"].unit_T_left)
    assert np.std(lengths) == pytest.approx(0.005, rel=0.15)
    assert np.std(centres) == pytest.approx(0.01, rel=0.15)
    assert np.sqrt(np.mean(np.square(angles)) / 3) == pytest.approx(2.0 * DEG2RAD, rel=0.15)


def test_calibrated_pelvis_to_knee_chain_carries_the_midpoint_error_only():
    """Femur length = |HJC − KJC| (paper Sec. II.B.4): the calibrated knee centre is off
    by the landmark-midpoint error (3 mm), not by the hip-centre and length errors summed
    (√(8² + 3²) ≈ 8.5 mm), as long as the knee is measured from the estimated hip centre."""
    errors = CalibrationErrorConfig(segment_length_std=0.003, joint_centre_std=0.008)
    rng = np.random.default_rng(3)
    truth = sample_subject(AnthropometryConfig(), rng)
    q = np.zeros(18)
    true_model = LowerLimbModel(truth)
    knee_true = {s: true_model.point_position(q, f"knee_centre_{s}") for s in ("r", "l")}
    ankle_true = true_model.point_position(q, "ankle_centre_r")
    knee_vertical, ankle_vertical = [], []
    for _ in range(300):
        model = LowerLimbModel(calibrated_subject(truth, errors, rng))
        for s in ("r", "l"):
            knee_vertical.append(model.point_position(q, f"knee_centre_{s}")[1] - knee_true[s][1])
        ankle_vertical.append(model.point_position(q, "ankle_centre_r")[1] - ankle_true[1])
    assert np.std(knee_vertical) == pytest.approx(0.003, rel=0.15)
    # Femur and tibia midpoint errors add up along the leg: √2 · 3 mm.
    assert np.std(ankle_vertical) == pytest.approx(np.sqrt(2) * 0.003, rel=0.15)


def test_switching_one_source_off_leaves_the_others_unchanged():
    paper = load_preset("paper2021")
    a = simulate_session(paper, duration=2.0, seed=9)
    b = simulate_session(with_(paper, "imu.gyroscope", noise_density=0.0), duration=2.0, seed=9)
    np.testing.assert_array_equal(a.imu["heel_r"].acc, b.imu["heel_r"].acc)
    np.testing.assert_array_equal(a.markers.position, b.markers.position)
    assert not np.array_equal(a.imu["heel_r"].gyro, b.imu["heel_r"].gyro)


def test_raw_stream_can_be_the_sessions_stream():
    config = with_(IDEAL, "imu.gyroscope", bias_std=0.05, scale_std=0.01)
    config = dataclasses.replace(config, imu=dataclasses.replace(config.imu, stream="raw"))
    session = simulate_session(config, duration=1.0, seed=4)
    s = session.truth.sensors
    np.testing.assert_array_equal(session.imu["heel_l"].gyro, s["heel_l__gyro_raw"])
    np.testing.assert_allclose(s["heel_l__gyro_calibrated"], s["heel_l__gyro"], atol=1e-10)
    assert session.metadata["imu_stream"] == "raw"


def test_motion_blur_alone_hides_fast_markers_and_adds_corner_noise():
    config = with_(IDEAL, "markers", exposure_time=0.008, max_blur_px=6.0)
    session = simulate_session(config, duration=4.0, seed=4)
    blur = session.truth.sensors["markers__blur_px"]
    assert blur.max() <= 6.0
    ideal = simulate_session(IDEAL, duration=4.0, seed=4)
    # The swinging heels are blurred beyond the limit; the sacrum never is.
    assert len(session.markers.for_unit("heel_r")) < 0.97 * len(ideal.markers.for_unit("heel_r"))
    assert len(session.markers.for_unit("sacrum")) == len(ideal.markers.for_unit("sacrum"))
    noisy = simulate_session(
        with_(IDEAL, "markers", exposure_time=0.008, corner_noise_px=0.2, blur_noise_gain=0.5), duration=4.0, seed=4
    )
    obs, s = noisy.markers, noisy.truth.sensors
    blur = s["markers__blur_px"]
    err = np.empty((len(obs), 8))
    for cam in obs.camera_names():
        rows = obs.camera == cam
        K = s[f"camera__{cam}__camera_matrix"]
        c_T_m = np.linalg.inv(s[f"camera__{cam}__w_T_camera"]) @ true_marker_poses(noisy)[rows]
        h = 0.018
        corners = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        pc = np.einsum("nij,kj->nki", c_T_m[:, :3, :3], corners) + c_T_m[:, None, :3, 3]
        uv = pc @ K.T
        err[rows] = (obs.corners[rows] - uv[..., :2] / uv[..., 2:]).reshape(-1, 8)
    sigma = 0.2 * (1 + 0.5 * blur)
    assert np.sqrt(np.mean((err / sigma[:, None]) ** 2)) == pytest.approx(1.0, rel=0.05)
    sharp, blurred = blur < 1.5, blur > 5.0
    assert np.sqrt(np.mean(err[blurred] ** 2)) > 2.5 * np.sqrt(np.mean(err[sharp] ** 2))


def test_segment_distance_known_answers():
    from gaitsam.sim.cameras import segment_distance

    p0 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    p1 = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    q0 = np.array([[0.5, 1.0, -1.0], [2.0, 0.0, 0.0], [0.2, 0.3, 0.0]])
    q1 = np.array([[0.5, 1.0, 1.0], [3.0, 0.0, 0.0], [0.8, 0.3, 0.0]])
    dist, s = segment_distance(p0, p1, q0, q1)
    np.testing.assert_allclose(dist, [1.0, 1.0, 0.3])
    np.testing.assert_allclose(s[:2], [0.5, 1.0])


def test_body_occlusion_alone_hides_each_heel_from_the_opposite_camera():
    config = with_(IDEAL, "markers", limb_radius=0.05)
    session = simulate_session(config, duration=4.0, seed=4)
    ideal = simulate_session(IDEAL, duration=4.0, seed=4)

    def rows(s, cam, unit):
        return int(np.sum((s.markers.camera == cam) & (s.markers.unit == unit)))

    # cam0 stands left of the walker: the left leg hides the right heel, never the left one.
    assert rows(session, "cam0", "heel_r") < 0.95 * rows(ideal, "cam0", "heel_r")
    assert rows(session, "cam0", "heel_l") == rows(ideal, "cam0", "heel_l")
    assert rows(session, "cam1", "heel_l") < 0.95 * rows(ideal, "cam1", "heel_l")
    assert rows(session, "cam1", "heel_r") == rows(ideal, "cam1", "heel_r")
    for cam in ("cam0", "cam1"):
        assert rows(session, cam, "sacrum") == rows(ideal, cam, "sacrum")


def test_natural_ippe_flips_and_their_resolution():
    noisy = with_(IDEAL, "markers", corner_noise_px=0.3)
    raw = simulate_session(noisy, duration=3.0, seed=4)
    tracked = simulate_session(with_(noisy, "markers", flip_resolved_probability=1.0), duration=3.0, seed=4)
    # 3.6 cm markers ~20 px wide: the mirrored solution often fits noisy corners better.
    assert raw.truth.sensors["markers__flipped"].mean() > 0.1
    assert not tracked.truth.sensors["markers__flipped"].any()
    # Resolving swaps the two solutions, the detections stay the same.
    np.testing.assert_array_equal(raw.markers.corners, tracked.markers.corners)
    flipped = raw.truth.sensors["markers__flipped"]
    np.testing.assert_allclose(raw.markers.alt_position[flipped], tracked.markers.position[flipped], atol=1e-12)


def test_clock_drift_alone_stretches_the_camera_clock():
    drift = 200.0
    session = simulate_session(with_(IDEAL, "clock", drift_ppm=drift), duration=5.0, seed=4)
    s = session.truth.sensors
    for cam in session.markers.camera_names():
        t_true, t_rec = s[f"camera__{cam}__t_true"], s[f"camera__{cam}__t_recorded"]
        slope = np.polyfit(t_true, t_rec - t_true, 1)[0]
        assert slope == pytest.approx(drift * 1e-6, rel=1e-6)
