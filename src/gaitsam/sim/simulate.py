"""Assemble a simulated :class:`~gaitsam.session.Session` with its truth.

The stages, each in its own module: true motion (:mod:`.motion`), true and
calibrated subject (:mod:`.anthropometry`), soft-tissue artefact (:mod:`.sta`),
true sensor kinematics (:mod:`.sensors`), IMU errors (:mod:`.imu`), cameras and
marker observations (:mod:`.cameras`).

Every random stage draws from its own generator ``default_rng([seed, stage])``:
switching one noise source off leaves every other draw unchanged, and a seed
always gives the same session.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaitsam.conventions import COORDINATE_INDEX, UNIT_NAMES, pose_from_position_quat, pose_to_position_quat
from gaitsam.model import LowerLimbModel
from gaitsam.session import ImuStream, MarkerObservations, Session, SessionTruth
from gaitsam.sim.anthropometry import calibrated_subject, sample_subject
from gaitsam.sim.cameras import capture_times, observe_marker, occluded_by_limbs, perturbed_extrinsics
from gaitsam.sim.config import SimConfig, load_preset
from gaitsam.sim.imu import simulate_sensor
from gaitsam.sim.motion import (
    GaitCycleTemplate,
    TreadmillGait,
    load_template,
    nominal_cycle,
    right_heel_strike_phase,
)
from gaitsam.sim.sensors import UnitTruth, marker_poses, segment_poses, unit_poses, unit_truth
from gaitsam.sim.sta import build_artefacts

logger = logging.getLogger(__name__)

# One random stream per stage (the second entry of the seed sequence).
_STREAM = {
    "subject": 1,
    "calibration": 2,
    "motion": 3,
    "sta": 4,
    "imu": 5,
    "cameras": 6,
    "markers": 7,
    "clock": 8,
}

FOOT_POINTS = ("heel_r", "heel_l", "toe_r", "toe_l")
STANCE_HEIGHT = 0.01
"""A heel within this height (m) of its lowest point is taken as on the belt."""


def _rng(seed: int, stage: str, *extra: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), _STREAM[stage], *extra])


@dataclass
class TreadmillSetup:
    """How a template was placed on the treadmill for one subject."""

    template: GaitCycleTemplate
    pelvis_height: float
    belt_speed: float
    stance_heel_velocity_std: float


def place_on_treadmill(template: GaitCycleTemplate, model: LowerLimbModel) -> TreadmillSetup:
    """Align the phase to right heel strike, put the feet on the floor, derive the belt speed.

    - Phase 0 is the right heel strike of Zeni et al. 2008 (Gait Posture 27:710): the
      right heel most forward relative to the sacrum.
    - ``pelvis_ty`` is set so that the lowest foot point of the cycle touches y = 0.
    - The belt speed is minus the mean forward velocity of the heels while on the belt,
      so the stance foot moves backwards at belt speed.
    """
    aligned = template.shifted(right_heel_strike_phase(template, model))
    _, q, v = nominal_cycle(aligned)
    ty = COORDINATE_INDEX["pelvis_ty"]
    q[:, ty] = 0.0
    lowest = min(model.point_positions_batch(q, p)[:, 1].min() for p in FOOT_POINTS)
    height = -float(lowest)
    q[:, ty] = height
    velocities = []
    for side in ("r", "l"):
        y = model.point_positions_batch(q, f"heel_{side}")[:, 1]
        on_belt = y < y.min() + STANCE_HEIGHT
        frame = model.point_frame(f"heel_{side}")
        for k in np.flatnonzero(on_belt):
            velocities.append(model.frame_velocity(q[k], v[k], frame)[0][0])
    velocities = np.asarray(velocities)
    return TreadmillSetup(
        template=aligned,
        pelvis_height=height,
        belt_speed=float(-velocities.mean()),
        stance_heel_velocity_std=float(velocities.std()),
    )


def simulate_session(
    preset: str | Path | SimConfig = "paper2021",
    *,
    duration: float = 60.0,
    seed: int = 1,
    name: str | None = None,
) -> Session:
    """Simulate one treadmill trial: see :mod:`gaitsam.sim` for what it contains."""
    config = load_preset(preset)
    if not duration > 0:
        raise ValueError(f"duration = {duration!r} s must be > 0")
    return Simulator(config, seed=seed).simulate(duration, name=name)


class Simulator:
    """Builds sessions from one :class:`SimConfig` and seed.

    Attributes (after :meth:`simulate`)
    -----------------------------------
    true_subject_, subject_ : Subject
    gait_ : TreadmillGait
    setup_ : TreadmillSetup
    model_ : LowerLimbModel
        Of the true subject.
    artefacts_ : dict of UnitArtefact or None
        The soft-tissue artefact of each unit.
    """

    def __init__(self, config: SimConfig, *, seed: int = 1) -> None:
        self.config = config
        self.seed = int(seed)

    def simulate(self, duration: float, *, name: str | None = None) -> Session:
        """One session of ``duration`` seconds (see :mod:`gaitsam.sim` for its content)."""
        cfg, seed = self.config, self.seed
        setup, gait, measures = self._motion_and_subject()
        # Truth at the IMU times (the IMU clock is the reference clock).
        rate = cfg.imu.rate_hz
        t_imu = np.arange(int(np.floor(duration * rate))) / rate
        Q, V, A = gait.evaluate(t_imu)
        self.artefacts_ = build_artefacts(cfg.sta, _rng(seed, "sta"), Q)
        sensors: dict[str, np.ndarray] = {"v": V, "a": A}
        sensors.update({f"anthropometry__{k}": np.asarray(v) for k, v in measures.items()})
        imu = self._imu_streams(t_imu, Q, V, A, sensors)
        markers, cameras, reported_offset = self._marker_observations(duration, sensors)
        sensors["belt_speed"] = np.asarray(setup.belt_speed)
        sensors["imu_to_camera_offset"] = np.asarray(cfg.clock.imu_to_camera_offset)
        sensors["clock_drift_ppm"] = np.asarray(cfg.clock.drift_ppm)
        sensors["right_heel_strikes"] = gait.heel_strike_times(duration)
        sensors["phase"] = gait.phase(t_imu)[0]
        metadata = {
            "name": name or f"sim_{cfg.name}_seed{seed}",
            "description": f"simulated treadmill walking, preset {cfg.name}, seed {seed}, {duration:g} s",
            "simulated": True,
            "preset": cfg.name,
            "seed": seed,
            "duration": float(duration),
            "motion_source": setup.template.source,
            "motion_unmapped": list(setup.template.unmapped),
            "motion_filled": list(setup.template.filled),
            "stride_time": float(gait.stride_time),
            "imu_stream": cfg.imu.stream,
            "hjc_method": cfg.anthropometry.hjc_method,
            # The full configuration: SimConfig.from_dict(metadata["sim_config"]) and the
            # seed rebuild this session exactly.
            "sim_config": cfg.to_dict(),
        }
        return Session(
            imu=imu,
            markers=markers,
            subject=self.subject_,
            truth=SessionTruth(t=t_imu, q=Q, subject=self.true_subject_, sensors=sensors),
            metadata=metadata,
            belt_speed=setup.belt_speed,
            cameras=cameras,
            imu_to_camera_offset=reported_offset,
        )

    # ------------------------------------------------------------------ stages
    def _motion_and_subject(self) -> tuple[TreadmillSetup, TreadmillGait, dict[str, float]]:
        """The true and calibrated subjects, and the treadmill walking of the true one."""
        cfg, seed = self.config, self.seed
        mc = cfg.motion
        stride_time = mc.stride_time if mc.stride_time > 0 else None
        template = load_template(
            mc.source,
            stride_time=stride_time,
            left_phase=mc.left_phase,
            pelvis_tilt_offset_deg=mc.pelvis_tilt_offset_deg,
        )
        measures: dict[str, float] = {}
        self.true_subject_ = sample_subject(
            cfg.anthropometry, _rng(seed, "subject"), name=f"sim_{cfg.name}_{seed}", measures=measures
        )
        self.subject_ = calibrated_subject(self.true_subject_, cfg.calibration, _rng(seed, "calibration"))
        self.model_ = LowerLimbModel(self.true_subject_)
        self.setup_ = place_on_treadmill(template, self.model_)
        rng_motion = _rng(seed, "motion")
        self.gait_ = TreadmillGait(
            self.setup_.template,
            cfg.variability,
            rng_motion,
            stride_time=stride_time,
            pelvis_height=self.setup_.pelvis_height,
            start_phase=float(rng_motion.uniform(0.0, 2 * np.pi)),
        )
        return self.setup_, self.gait_, measures

    def _imu_streams(
        self, t: np.ndarray, Q: np.ndarray, V: np.ndarray, A: np.ndarray, sensors: dict[str, np.ndarray]
    ) -> dict[str, ImuStream]:
        """Each unit's true kinematics and IMU streams; the truth goes into ``sensors``."""
        truths = {}
        for unit in UNIT_NAMES:
            art = None if self.artefacts_ is None else self.artefacts_[unit]
            truths[unit] = unit_truth(self.model_, unit, t, Q, V, A, art)
        return imu_streams(self.config, self.seed, t, truths, sensors)

    def _marker_observations(
        self, duration: float, sensors: dict[str, np.ndarray]
    ) -> tuple[MarkerObservations, dict[str, np.ndarray], float | None]:
        """Every camera's marker rows, the calibrated camera poses and the reported clock offset."""
        model, gait = self.model_, self.gait_
        segments = tuple(self.true_subject_.units[u].segment for u in UNIT_NAMES)

        def poses_at(t: np.ndarray) -> dict[str, np.ndarray]:
            Q, V, A = gait.evaluate(t)
            T_seg = segment_poses(model, Q, segments)
            out = {}
            for unit in UNIT_NAMES:
                art = None if self.artefacts_ is None else self.artefacts_[unit]
                segment = self.true_subject_.units[unit].segment
                out[unit] = unit_poses(model, unit, t, Q, art, V, A, w_T_segment=T_seg[segment])
            return out

        def joint_centres_at(t: np.ndarray) -> dict[str, np.ndarray]:
            Q = gait.evaluate(t)[0]
            return {p: model.point_positions_batch(Q, p) for p in LIMB_POINTS}

        return marker_observations(self.config, self.seed, duration, model, poses_at, joint_centres_at, sensors)


LIMB_POINTS = tuple(f"{joint}_centre_{side}" for side in ("r", "l") for joint in ("hip", "knee", "ankle"))
"""The joint centres whose thigh and shank cylinders hide the other leg's markers."""


def imu_streams(
    config: SimConfig, seed: int, t: np.ndarray, truths: dict[str, UnitTruth], sensors: dict[str, np.ndarray]
) -> dict[str, ImuStream]:
    """Every unit's IMU stream from its true kinematics ``truths[unit]`` at times ``t``.

    The preset's IMU error model (:func:`gaitsam.sim.imu.simulate_sensor`) draws from the
    stream ``(seed, "imu", unit index, sensor)``; the truth goes into ``sensors``.
    """
    cfg = config
    imu: dict[str, ImuStream] = {}
    for u, unit in enumerate(UNIT_NAMES):
        truth = truths[unit]
        acc = simulate_sensor(truth.specific_force, cfg.imu.rate_hz, cfg.imu.accelerometer, _rng(seed, "imu", u, 0))
        gyro = simulate_sensor(truth.gyro, cfg.imu.rate_hz, cfg.imu.gyroscope, _rng(seed, "imu", u, 1))
        if cfg.imu.stream == "raw":
            imu[unit] = ImuStream(t=t, acc=acc.raw, gyro=gyro.raw)
        else:
            imu[unit] = ImuStream(t=t, acc=acc.calibrated, gyro=gyro.calibrated)
        sensors[f"{unit}__w_T_unit"] = truth.w_T_unit
        sensors[f"{unit}__w_T_imu"] = truth.w_T_imu
        sensors[f"{unit}__w_v_imu"] = truth.w_v_imu
        sensors[f"{unit}__gyro"] = truth.gyro
        sensors[f"{unit}__acc"] = truth.specific_force
        for label, out in (("acc", acc), ("gyro", gyro)):
            sensors[f"{unit}__{label}_raw"] = out.raw
            sensors[f"{unit}__{label}_calibrated"] = out.calibrated
            sensors[f"{unit}__{label}_white_noise"] = out.white_noise
            sensors[f"{unit}__{label}_bias_walk"] = out.bias_walk
            sensors[f"{unit}__{label}_saturated"] = out.saturated
            sensors[f"{unit}__{label}_M"] = out.true_intrinsics.M
            sensors[f"{unit}__{label}_b"] = out.true_intrinsics.b
            sensors[f"{unit}__{label}_M_calibrated"] = out.estimated_intrinsics.M
            sensors[f"{unit}__{label}_b_calibrated"] = out.estimated_intrinsics.b
    return imu


def marker_observations(
    config: SimConfig,
    seed: int,
    duration: float,
    model: LowerLimbModel,
    unit_poses_at: Callable[[np.ndarray], dict[str, np.ndarray]],
    joint_centres_at: Callable[[np.ndarray], dict[str, np.ndarray]],
    sensors: dict[str, np.ndarray],
) -> tuple[MarkerObservations, dict[str, np.ndarray], float | None]:
    """Every camera's marker rows, the calibrated camera poses and the reported clock offset.

    Parameters
    ----------
    model : LowerLimbModel
        Of the true subject: its units give the bracelets' geometry, marker ids and sizes.
    unit_poses_at : callable
        ``t (N,) -> {unit: w_T_unit (N, 4, 4)}``, the true unit poses at any times.
    joint_centres_at : callable
        ``t (N,) -> {point: (N, 3)}`` for :data:`LIMB_POINTS` (body occlusion).
    sensors : dict
        Receives the cameras' and the marker rows' truth.
    """
    cfg = config
    clock = cfg.clock
    offset = clock.imu_to_camera_offset
    rng_clock = _rng(seed, "clock")
    reported_offset = offset + rng_clock.normal(0.0, clock.offset_calibration_std) if clock.report_offset else None
    rows: list[dict] = []
    cameras: dict[str, np.ndarray] = {}
    for c, cam_cfg in enumerate(cfg.cameras):
        rng_cam = _rng(seed, "cameras", c)
        w_T_cam = cam_cfg.w_T_camera()
        w_T_cam_est = perturbed_extrinsics(w_T_cam, cfg.markers, rng_cam)
        camera = cam_cfg.camera(w_T_cam)
        cameras[cam_cfg.name] = w_T_cam_est
        capture = capture_times(cam_cfg, cfg.markers, duration, offset, rng_cam, clock.drift_ppm)
        key = f"camera__{cam_cfg.name}__"
        sensors[key + "w_T_camera"] = w_T_cam
        sensors[key + "camera_matrix"] = camera.camera_matrix
        sensors[key + "image_size"] = np.asarray(camera.image_size)
        sensors[key + "frame"] = capture.frame
        sensors[key + "t_true"] = capture.t_true
        sensors[key + "t_recorded"] = capture.t_recorded
        rows += _camera_rows(
            cfg, seed, c, camera, w_T_cam, w_T_cam_est, capture, model, unit_poses_at, joint_centres_at
        )
    markers, marker_truth = _assemble_markers(rows)
    sensors.update(marker_truth)
    return markers, cameras, reported_offset


def _camera_rows(
    cfg: SimConfig,
    seed: int,
    c: int,
    camera,
    w_T_cam: np.ndarray,
    w_T_cam_est: np.ndarray,
    capture,
    model: LowerLimbModel,
    unit_poses_at: Callable[[np.ndarray], dict[str, np.ndarray]],
    joint_centres_at: Callable[[np.ndarray], dict[str, np.ndarray]],
) -> list[dict]:
    """What camera ``c`` reports of every marker over its kept frames."""
    half = 0.5 * cfg.markers.exposure_time
    # The frame times, then the start and end of each exposure (for motion blur).
    epochs = [capture.t_true] + ([capture.t_true - half, capture.t_true + half] if half > 0 else [])
    unit_poses_by_epoch = [unit_poses_at(t_epoch) for t_epoch in epochs]
    limb_points = joint_centres_at(capture.t_true) if cfg.markers.limb_radius > 0 else {}
    rows = []
    for u, unit in enumerate(UNIT_NAMES):
        placement = model.subject.units[unit]
        poses = [marker_poses(model, unit, by_unit[unit]) for by_unit in unit_poses_by_epoch]
        limbs = _occluding_limbs(model, unit, limb_points) if cfg.markers.limb_radius > 0 else []
        for r, (role, w_T_marker) in enumerate(poses[0].items()):
            exposure = (poses[1][role], poses[2][role]) if half > 0 else None
            occluded = None
            if limbs:
                occluded = occluded_by_limbs(w_T_cam[:3, 3], w_T_marker[:, :3, 3], limbs, cfg.markers.limb_radius)
            got = observe_marker(
                camera,
                w_T_cam,
                w_T_cam_est,
                w_T_marker,
                placement.marker_size,
                cfg.markers,
                _rng(seed, "markers", c, u, r),
                exposure,
                occluded,
            )
            rows.append(
                {
                    "camera": camera.name,
                    "unit": unit,
                    "role": role,
                    "marker_id": placement.marker_ids[role],
                    "t": capture.t_recorded[got.index],
                    "frame": capture.frame[got.index],
                    "t_true": capture.t_true[got.index],
                    "obs": got,
                    "w_T_true": w_T_marker[got.index],
                    "blur_px": got.blur_px[got.index],
                }
            )
    return rows


def _occluding_limbs(model: LowerLimbModel, unit: str, points: dict[str, np.ndarray]) -> list:
    """Thigh and shank of the leg opposite a heel unit (nothing occludes the sacrum from behind)."""
    if unit == "sacrum":
        return []
    other = "l" if unit.endswith("_r") else "r"
    return [
        (points[f"hip_centre_{other}"], points[f"knee_centre_{other}"]),
        (points[f"knee_centre_{other}"], points[f"ankle_centre_{other}"]),
    ]


def true_marker_poses(session: Session) -> np.ndarray:
    """The true pose ``w_T_marker`` (N, 4, 4) at capture of every row of ``session.markers``."""
    s = session.truth.sensors
    return pose_from_position_quat(s["markers__true_position"], s["markers__true_quaternion"])


def _assemble_markers(rows: list[dict]) -> tuple[MarkerObservations, dict[str, np.ndarray]]:
    """Stack the per-marker rows, sort them as ``markers.csv`` is, and keep their truth."""
    if not rows or sum(len(r["t"]) for r in rows) == 0:
        return MarkerObservations.empty(), {}

    def cat(key):
        return np.concatenate([r[key] for r in rows])

    def rep(key):
        return np.concatenate([np.full(len(r["t"]), r[key]) for r in rows])

    W = np.concatenate([r["obs"].w_T_marker for r in rows])
    W_alt = np.concatenate([r["obs"].w_T_alt for r in rows])
    p, q = pose_to_position_quat(W)
    has_alt = np.isfinite(W_alt).all(axis=(1, 2))
    p_alt = np.full((W.shape[0], 3), np.nan)
    q_alt = np.full((W.shape[0], 4), np.nan)
    if has_alt.any():
        p_alt[has_alt], q_alt[has_alt] = pose_to_position_quat(W_alt[has_alt])
    obs = MarkerObservations(
        t=cat("t"),
        frame=cat("frame"),
        camera=rep("camera"),
        unit=rep("unit"),
        role=rep("role"),
        marker_id=rep("marker_id"),
        position=p,
        quaternion=q,
        reproj_error=np.concatenate([r["obs"].reproj_error for r in rows]),
        alt_position=p_alt,
        alt_quaternion=q_alt,
        alt_reproj_error=np.concatenate([r["obs"].alt_reproj_error for r in rows]),
        corners=np.concatenate([r["obs"].corners for r in rows]),
    )
    true_position, true_quaternion = pose_to_position_quat(np.concatenate([r["w_T_true"] for r in rows]))
    truth = {
        "markers__t_true": cat("t_true"),
        "markers__true_position": true_position,
        "markers__true_quaternion": true_quaternion,
        "markers__flipped": np.concatenate([r["obs"].flipped for r in rows]),
        "markers__blur_px": cat("blur_px"),
    }
    # The same order as MarkerObservations.sorted(), applied to the truth columns too.
    order = _sort_order(obs)
    return obs.select(order), {k: v[order] for k, v in truth.items()}


def _sort_order(obs: MarkerObservations) -> np.ndarray:
    probe = MarkerObservations(
        t=obs.t,
        frame=np.arange(len(obs)),  # carries the row index through the sort
        camera=obs.camera,
        unit=obs.unit,
        role=obs.role,
        marker_id=obs.marker_id,
        position=obs.position,
        quaternion=obs.quaternion,
    )
    # sorted() orders by (t, camera, unit, role, marker_id); frame never enters the key.
    return probe.sorted().frame
