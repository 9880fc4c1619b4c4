"""Simulated recordings for every calibration step, with their ground truth.

- :func:`imu_multipose_recording`: a unit left still, then held in a series of static
  orientations with smooth rotations between them (Tedaldi et al. 2014 protocol),
  through a known intrinsic error model and MPU-6050 noise.
- :func:`unit_dynamic_recording`: a unit waved in front of a camera: gyroscope at
  100 Hz on its own clock, central-marker orientations at 60 Hz (IMU-to-marker
  rotation and clock offset).
- :func:`bracelet_static_poses`: N static poses of a unit in view with all three
  markers detected (paper Eq. 2; the paper used 50), optionally with flipped poses.
- :func:`landmark_pinpointing`: the 11 anatomical landmarks pin-pointed with the wand
  in a static posture, plus the units' static poses, for a subject whose hip joint
  centres follow Bell's regression.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from gaitsam.calibration.imu_intrinsics import AccelerometerModel, GyroscopeModel
from gaitsam.conventions import GRAVITY, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject

# MPU-6050 datasheet: accelerometer noise density 400 µg/√Hz, gyroscope 0.005 °/s/√Hz.
MPU6050_ACC_NOISE_DENSITY = 400e-6 * 9.81  # m/s²/√Hz
MPU6050_GYRO_NOISE_DENSITY = np.deg2rad(0.005)  # rad/s/√Hz


@dataclass
class CalibrationProtocolConfig:
    """The lab's calibration protocol and the errors of what it measures (preset ``[calibration_protocol]``).

    Attributes
    ----------
    palpation_bias_std : float
        Per landmark and per axis (m): where the examiner places the tip relative to the
        bony landmark, the same every time in one session (the inter-examiner part of
        palpation error).  Repeated pointing does not average it.
    pointing_std : float
        Per pointing and per axis (m): re-palpation and tip placement (intra-examiner),
        averaged by repeated pointing.
    pointings : int
        Pointings of each landmark per static posture.
    foot_landmarks : bool
        Also point the posterior calcaneus and the second metatarsal head of each foot
        (:data:`gaitsam.calibration.anatomy.FOOT_LANDMARK_NAMES`).
    pointing_hold_s, pointing_gap_s : float
        The tip held on the landmark, then moved to the next one.
    static_postures : int
        Static postures recorded (landmarks pointed again in each).
    static_lead_s : float
        Still standing before the first pointing.
    sway_rotation_std_deg : float
        Postural sway while standing: the body's forward lean about the ankles (deg RMS;
        sideways half of it; 0.05–0.5 Hz).  0.3° moves the pelvis by about 5 mm.
    posture_angle_std_deg : float
        Spread of the standing posture's hip and knee angles between subjects and postures.
    wand_marker_size, wand_tip_length : float
        The wand's marker side and the tip's distance from the marker centre (m).
    pivot_s : float
        Duration of the pivot recording.
    bracelet_poses, bracelet_hold_s, bracelet_move_s : float
        Static poses of each unit for its bracelet transforms (paper: 50).
    wave_s : float
        Duration of each unit's wave recording.
    multipose_poses : int
        Static orientations of the IMU intrinsic recording (Tedaldi: at least 9).
    hip_motion_s : float
        Duration of each functional hip recording.
    hip_flexion_amplitude_deg, hip_abduction_amplitude_deg : float
        Range of the hip movement (± about the standing posture).
    hip_knee_flexion_deg : float
        Knee flexion held during the hip movement, on top of which the knee flexes by
        ``hip_knee_coupling`` × the hip flexion (a "straight" knee is never quite straight).
    hip_knee_coupling : float
    hip_knee_wobble_deg, hip_ankle_wobble_deg : float
        RMS of the knee's and of the ankle's (flexion and subtalar) wobble during the hip
        movement (deg).  The knee's matters most: the heel unit is 0.8 m from it.
    """

    palpation_bias_std: float = 0.0
    pointing_std: float = 0.0
    pointings: int = 1
    foot_landmarks: bool = False
    pointing_hold_s: float = 0.5
    pointing_gap_s: float = 1.0
    static_postures: int = 1
    static_lead_s: float = 2.0
    sway_rotation_std_deg: float = 0.0
    posture_angle_std_deg: float = 2.0
    wand_marker_size: float = 0.08
    wand_tip_length: float = 0.25
    pivot_s: float = 6.0
    bracelet_poses: int = 50
    bracelet_hold_s: float = 0.8
    bracelet_move_s: float = 0.6
    wave_s: float = 20.0
    multipose_poses: int = 12
    hip_motion_s: float = 20.0
    hip_flexion_amplitude_deg: float = 25.0
    hip_abduction_amplitude_deg: float = 15.0
    hip_knee_flexion_deg: float = 0.0
    hip_knee_coupling: float = 0.0
    hip_knee_wobble_deg: float = 0.0
    hip_ankle_wobble_deg: float = 0.0


def white_noise_std(density: float, rate_hz: float) -> float:
    """Per-sample standard deviation of white noise of a given density, sampled at rate_hz
    (bandwidth = Nyquist)."""
    return density * np.sqrt(rate_hz / 2.0)


def _minimum_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s(τ) and ds/dτ of the minimum-jerk step 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1]."""
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5, 30 * tau**2 - 60 * tau**3 + 30 * tau**4


@dataclass
class MultiPoseRecording:
    t: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    accelerometer: AccelerometerModel
    gyroscope: GyroscopeModel
    orientations: list[np.ndarray] = field(default_factory=list)  # world_R_body of each static pose


def imu_multipose_recording(
    *,
    n_poses: int = 12,
    initial_static_s: float = 3.0,
    static_s: float = 3.0,
    move_s: float = 1.5,
    rate_hz: float = 100.0,
    accelerometer: AccelerometerModel | None = None,
    gyroscope: GyroscopeModel | None = None,
    acc_noise_std: float | None = None,
    gyro_noise_std: float | None = None,
    seed: int = 0,
) -> MultiPoseRecording:
    """A static multi-pose IMU recording through a known intrinsic error model.

    The default error model is a typical uncalibrated MPU-6050: scale errors of a
    few per cent, misalignments of a few tenths of a degree, accelerometer biases of
    ~0.1 m/s² and gyroscope biases of ~1 °/s.
    """
    rng = np.random.default_rng(seed)
    if accelerometer is None:
        accelerometer = AccelerometerModel(
            misalignment=np.deg2rad(rng.uniform(-0.5, 0.5, 3)),
            scale=1.0 + rng.uniform(-0.03, 0.03, 3),
            bias=rng.uniform(-0.15, 0.15, 3),
        )
    if gyroscope is None:
        gyroscope = GyroscopeModel(
            misalignment=np.deg2rad(rng.uniform(-0.5, 0.5, 6)),
            scale=1.0 + rng.uniform(-0.03, 0.03, 3),
            bias=np.deg2rad(rng.uniform(-2.0, 2.0, 3)),
        )
    acc_noise_std = white_noise_std(MPU6050_ACC_NOISE_DENSITY, rate_hz) if acc_noise_std is None else acc_noise_std
    gyro_noise_std = white_noise_std(MPU6050_GYRO_NOISE_DENSITY, rate_hz) if gyro_noise_std is None else gyro_noise_std
    t, f_true, omega, orientations = multipose_motion(
        rng, n_poses=n_poses, initial_static_s=initial_static_s, static_s=static_s, move_s=move_s, rate_hz=rate_hz
    )
    acc = accelerometer.invert(f_true) + rng.normal(0.0, acc_noise_std, f_true.shape)
    gyro = gyroscope.invert(omega) + rng.normal(0.0, gyro_noise_std, omega.shape)
    return MultiPoseRecording(t, acc, gyro, accelerometer, gyroscope, orientations)


def multipose_motion(
    rng: np.random.Generator,
    *,
    n_poses: int = 12,
    initial_static_s: float = 3.0,
    static_s: float = 3.0,
    move_s: float = 1.5,
    rate_hz: float = 100.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """True signals of the Tedaldi protocol: still, then ``n_poses − 1`` turns between static poses.

    Returns ``t``, the true specific force and body angular velocity (N, 3) in the sensor
    frame, and ``world_R_body`` of each static pose.  The sensor turns about its own origin
    (the translational acceleration of a hand-held turn is left out).
    """
    dt = 1.0 / rate_hz
    R = Rotation.random(random_state=rng).as_matrix()
    orientations = [R]
    t_parts, omega_parts, R_parts = [], [], []
    t0 = 0.0

    def hold(R: np.ndarray, duration: float) -> None:
        nonlocal t0
        n = round(duration / dt)
        t_parts.append(t0 + dt * np.arange(n))
        omega_parts.append(np.zeros((n, 3)))
        R_parts.append(np.repeat(R[None], n, axis=0))
        t0 += n * dt

    hold(R, initial_static_s + static_s)
    for _ in range(n_poses - 1):
        # Turn 70–110° about an axis at least 30° away from the gravity direction, so that
        # each new pose sees gravity from a new direction.
        while True:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            g_body = R.T @ np.array([0.0, 1.0, 0.0])
            if abs(axis @ g_body) < np.cos(np.deg2rad(30.0)):
                break
        angle = np.deg2rad(rng.uniform(70.0, 110.0))
        n = round(move_s / dt)
        tau = np.arange(n) / n
        s, ds = _minimum_jerk(tau)
        t_parts.append(t0 + dt * np.arange(n))
        omega_parts.append(np.outer(ds * angle / move_s, axis))  # body-frame angular velocity
        R_parts.append(np.array([R @ Rotation.from_rotvec(axis * angle * si).as_matrix() for si in s]))
        t0 += n * dt
        R = R @ Rotation.from_rotvec(axis * angle).as_matrix()
        orientations.append(R)
        hold(R, static_s)
    t = np.concatenate(t_parts)
    omega = np.concatenate(omega_parts)
    Rs = np.concatenate(R_parts)
    # Rotation about the sensor's own origin: the specific force is −g seen in the body frame.
    f_true = np.einsum("nji,j->ni", Rs, -GRAVITY)
    return t, f_true, omega, orientations


@dataclass
class DynamicUnitRecording:
    t_imu: np.ndarray  # IMU clock
    gyro: np.ndarray  # IMU frame, rad/s
    t_camera: np.ndarray  # camera clock
    w_R_v: np.ndarray  # (M, 3, 3) central-marker orientations
    v_R_imu: np.ndarray
    time_offset: float  # camera time = IMU time + time_offset


def unit_dynamic_recording(
    *,
    duration_s: float = 20.0,
    imu_rate_hz: float = 100.0,
    camera_rate_hz: float = 60.0,
    v_R_imu: np.ndarray | None = None,
    time_offset_s: float = 0.0237,
    gyro_noise_std: float | None = None,
    marker_rotation_noise_deg: float = 0.5,
    seed: int = 0,
) -> DynamicUnitRecording:
    """A unit waved in view of a camera: smooth 3-D rotations of up to ~4 rad/s."""
    rng = np.random.default_rng(seed)
    if v_R_imu is None:
        v_R_imu = Rotation.from_euler("zyx", [90.0, 2.0, -1.5], degrees=True).as_matrix()
    gyro_noise_std = (
        white_noise_std(MPU6050_GYRO_NOISE_DENSITY, imu_rate_hz) if gyro_noise_std is None else gyro_noise_std
    )
    freqs = rng.uniform(0.3, 1.2, (3, 3))
    amps = rng.uniform(0.2, 0.6, (3, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 3))

    def phi(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        arg = 2 * np.pi * freqs[None] * t[:, None, None] + phases[None]
        value = np.sum(amps[None] * np.sin(arg), axis=2)
        rate = np.sum(amps[None] * 2 * np.pi * freqs[None] * np.cos(arg), axis=2)
        return value, rate

    # The IMU samples the motion at camera-clock times t_imu + offset.
    t_imu = np.arange(0.0, duration_s, 1.0 / imu_rate_hz)
    value, rate = phi(t_imu + time_offset_s)
    # Body angular velocity of R = Exp(φ): ω = Jr(φ) φ̇ (pin.Jexp3 is the right Jacobian).
    omega_v = np.array([pin.Jexp3(p) @ r for p, r in zip(value, rate)])
    gyro = omega_v @ v_R_imu + rng.normal(0.0, gyro_noise_std, omega_v.shape)  # (v_R_imuᵀ ω)ᵀ
    t_camera = np.arange(0.0, duration_s, 1.0 / camera_rate_hz)
    value_c, _ = phi(t_camera)
    noise = Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(marker_rotation_noise_deg), (t_camera.size, 3)))
    w_R_v = (Rotation.from_rotvec(value_c) * noise).as_matrix()
    return DynamicUnitRecording(t_imu, gyro, t_camera, w_R_v, v_R_imu, time_offset_s)


def ippe_flip(w_R_m: np.ndarray, to_camera: np.ndarray) -> np.ndarray:
    """The other solution of planar pose ambiguity (IPPE): the marker normal mirrored
    about the viewing ray, n' = 2 (n·r) r − n, by a rotation about n × r."""
    r = to_camera / np.linalg.norm(to_camera)
    n = w_R_m[:, 2]
    axis = np.cross(n, r)
    angle = 2.0 * np.arctan2(np.linalg.norm(axis), n @ r)
    if np.linalg.norm(axis) < 1e-12:
        return w_R_m.copy()
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix() @ w_R_m


def bracelet_static_poses(
    *,
    unit_T_left: np.ndarray,
    unit_T_right: np.ndarray,
    n_poses: int = 50,
    position_noise_m: float = 0.001,
    rotation_noise_deg: float = 0.5,
    flipped: tuple[int, ...] = (),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observed world poses (N, 4, 4) of the central, left and right markers.

    Each pose is a static pose averaged over a short still period, so its noise is
    that of an average (default 1 mm, 0.5°).  Poses listed in ``flipped`` have their
    left marker replaced by its IPPE mirror solution (:func:`ippe_flip`, seen from a
    camera 1.5 m behind): an ArUco flip.
    """
    rng = np.random.default_rng(seed)
    camera = np.array([-1.5, 0.8, 0.0])

    def noisy(T: np.ndarray) -> np.ndarray:
        out = T.copy()
        out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(rng.normal(0, np.deg2rad(rotation_noise_deg), 3)).as_matrix()
        out[:3, 3] += rng.normal(0.0, position_noise_m, 3)
        return out

    central, left, right = [], [], []
    for k in range(n_poses):
        # Facing the camera (marker Z towards −X) within ±35°, 1–2 m away.
        base = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T
        R = base @ Rotation.from_euler("xyz", rng.uniform(-35, 35, 3), degrees=True).as_matrix()
        w_T_c = np.eye(4)
        w_T_c[:3, :3] = R
        w_T_c[:3, 3] = [rng.uniform(0.0, 0.6), rng.uniform(0.1, 1.0), rng.uniform(-0.4, 0.4)]
        w_T_l = w_T_c @ unit_T_left
        w_T_r = w_T_c @ unit_T_right
        if k in flipped:
            w_T_l = w_T_l.copy()
            w_T_l[:3, :3] = ippe_flip(w_T_l[:3, :3], camera - w_T_l[:3, 3])
        central.append(noisy(w_T_c))
        left.append(noisy(w_T_l))
        right.append(noisy(w_T_r))
    return np.array(central), np.array(left), np.array(right)


@dataclass
class LandmarkRecording:
    landmarks: dict[str, np.ndarray]
    unit_poses: dict[str, np.ndarray]
    subject: Subject  # the truth
    q_static: np.ndarray
    pelvis_width: float
    pelvis_depth: float


def bell_subject(
    *,
    pelvis_width: float = 0.24,
    pelvis_depth: float = 0.16,
    base: Subject | None = None,
) -> Subject:
    """A subject whose hip joint centres follow Bell et al. 1989 for its pelvis width."""
    base = base if base is not None else Subject()
    d = base.to_dict()
    for side, sign in (("r", 1.0), ("l", -1.0)):
        d["skeleton"][f"hip_centre_{side}"] = [-0.19 * pelvis_width, -0.30 * pelvis_width, sign * 0.36 * pelvis_width]
    subject = Subject.from_dict(d)
    subject.name = base.name
    return subject


def landmark_pinpointing(
    *,
    subject: Subject | None = None,
    q_static: np.ndarray | None = None,
    pelvis_width: float = 0.24,
    pelvis_depth: float = 0.16,
    knee_width: float = 0.10,
    ankle_width: float = 0.07,
    wand_noise_m: float = 0.002,
    unit_position_noise_m: float = 0.0,
    seed: int = 0,
) -> LandmarkRecording:
    """Landmarks pin-pointed with the wand in a static standing posture.

    The true subject's hip joint centres follow Bell's regression for ``pelvis_width``
    (inter-ASIS distance), so that an anatomical calibration with Bell recovers them.
    Epicondyles and malleoli straddle the knee and ankle centres along the segment's
    Z (medio-lateral) axis.
    """
    rng = np.random.default_rng(seed)
    truth = subject if subject is not None else bell_subject(pelvis_width=pelvis_width, pelvis_depth=pelvis_depth)
    model = LowerLimbModel(truth)
    if q_static is None:
        q_static = np.zeros(18)
        q_static[:6] = [np.deg2rad(-8.0), np.deg2rad(1.0), np.deg2rad(3.0), 0.3, 0.93, 0.05]
        q_static[6:12] = np.deg2rad([4.0, -2.0, 5.0, -3.0, 2.0, 1.0])
        q_static[12:18] = np.deg2rad([3.0, -3.0, 4.0, -4.0, 1.0, 2.0])
    w_T = {seg: model.segment_pose(q_static, seg) for seg in ("pelvis", "femur_r", "tibia_r", "femur_l", "tibia_l")}

    def world(seg: str, p) -> np.ndarray:
        return w_T[seg][:3, :3] @ np.asarray(p, dtype=float) + w_T[seg][:3, 3]

    lm = {
        "asis_r": world("pelvis", [0.0, 0.0, pelvis_width / 2]),
        "asis_l": world("pelvis", [0.0, 0.0, -pelvis_width / 2]),
        "mid_psis": world("pelvis", [-pelvis_depth, 0.0, 0.0]),
    }
    for side, lateral in (("r", 1.0), ("l", -1.0)):
        lf = truth.femur_length(side)
        lt = truth.tibia_length(side)
        lm[f"lateral_epicondyle_{side}"] = world(f"femur_{side}", [0.0, -lf, lateral * knee_width / 2])
        lm[f"medial_epicondyle_{side}"] = world(f"femur_{side}", [0.0, -lf, -lateral * knee_width / 2])
        lm[f"lateral_malleolus_{side}"] = world(f"tibia_{side}", [0.0, -lt, lateral * ankle_width / 2])
        lm[f"medial_malleolus_{side}"] = world(f"tibia_{side}", [0.0, -lt, -lateral * ankle_width / 2])
    landmarks = {k: v + rng.normal(0.0, wand_noise_m, 3) for k, v in lm.items()}
    unit_poses = {}
    for unit in UNIT_NAMES:
        T = model.unit_pose(q_static, unit)
        T[:3, 3] += rng.normal(0.0, unit_position_noise_m, 3) if unit_position_noise_m > 0 else 0.0
        unit_poses[unit] = T
    return LandmarkRecording(landmarks, unit_poses, truth, np.asarray(q_static), pelvis_width, pelvis_depth)
