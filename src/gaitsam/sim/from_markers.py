"""Sessions driven by real marker trajectories, judged against a same-model reference.

The simulator's other sessions move the project's own model; here the motion is a real
marker trial (C3D or TRC, overground or treadmill: :mod:`gaitsam.mocap.trial`):

1. **Unit poses from the trial's own skin markers.**  Each unit sits on a frame built
   from the markers near it (sacrum: the sacral marker or mid-PSIS with the ASIS;
   heels: the heel marker with the toe and the ankle or forefoot markers, or the foot
   frame the file stores), as the marker set's table says
   (:mod:`gaitsam.mocap.marker_sets`).  The unit therefore moves with the skin under
   it: it carries the trial's real soft-tissue artefact, and the preset's ``[sta]``
   model is not used.
2. **Continuous unit motion.**  The filtered unit poses are interpolated by a quintic
   spline (positions) and a rotation spline (Ruban's cubic rotation-vector spline,
   :class:`scipy.spatial.transform.RotationSpline`), whose exact derivatives give the
   IMU's angular rate and specific force at any time:
   ``ω_imu = R_uiᵀ ω_u``, ``f = R_imuᵀ (p̈_u + R_u (α_u × r + ω_u × (ω_u × r)) − g)``
   with ``ω_u, α_u`` the unit's body angular velocity and acceleration and ``r`` the
   IMU's position in the unit frame.
3. **Sensor streams from the preset**, exactly as for simulated motion: the IMU error
   model (:func:`gaitsam.sim.simulate.imu_streams`), the cameras, their detection,
   flips, blur and occlusions (:func:`gaitsam.sim.simulate.marker_observations`), the
   clocks, and the calibration errors of the preset's ``[calibration]`` table.
4. **The truth is the same-model reference**: multibody kinematics optimisation of the
   18-DoF model on all the trial's markers (:mod:`gaitsam.mocap.kinematics`), with the
   subject scaled from the static trial when one is given, else from the trial.  The
   true subject is that scaled model with each unit at its mean pose on its segment over
   the trial; the session's (calibrated) subject adds the preset's calibration errors.
   The reference's own marker residuals, and the file's Plug-in-Gait angles as a second,
   labelled reference, are in the truth's sensors.

Truth sensors beyond those of :mod:`gaitsam.sim` (``truth/sensors.npz``)
------------------------------------------------------------------------
``reference__residual`` (N, M) marker-to-virtual-marker distances (m, NaN where the
marker is missing), ``reference__labels`` (M,), ``pig__<name>`` (N, 3) the file's angles
(deg) on the truth's times, ``belt_speed``, ``imu_to_camera_offset``, ``clock_drift_ppm``, ``right_heel_strikes``
(the file's right foot strikes, when it has events).
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.spatial.transform import Rotation, RotationSpline

from gaitsam.conventions import GRAVITY, UNIT_NAMES
from gaitsam.mocap.kinematics import KinematicsFit, MarkerModel, MultibodyKinematics, calibrate_marker_model
from gaitsam.mocap.marker_sets import UnitFrame, unit_frame
from gaitsam.mocap.trial import MocapTrial, load_mocap_trial
from gaitsam.model import LowerLimbModel
from gaitsam.session import Session, SessionTruth
from gaitsam.sim.anthropometry import calibrated_subject
from gaitsam.sim.config import SimConfig, load_preset
from gaitsam.sim.sensors import UnitTruth
from gaitsam.sim.simulate import LIMB_POINTS, _rng, imu_streams, marker_observations
from gaitsam.subject import Subject, default_units

logger = logging.getLogger(__name__)


class MarkerDrivenError(ValueError):
    """A trial that cannot drive a session; the message names the file and the fix."""


@dataclass
class PoseTrajectory:
    """A smooth pose trajectory through sampled poses, with exact derivatives.

    Positions follow a quintic interpolating spline, orientations Scipy's
    :class:`~scipy.spatial.transform.RotationSpline` (continuous angular acceleration).
    Outside the sampled span both extrapolate; :attr:`t_start`, :attr:`t_end` bound it.
    """

    t_start: float
    t_end: float
    _position: object
    _rotation: RotationSpline

    @classmethod
    def fit(cls, t: np.ndarray, w_T: np.ndarray) -> PoseTrajectory:
        t = np.asarray(t, dtype=float)
        w_T = np.asarray(w_T, dtype=float)
        if not np.isfinite(w_T).all():
            raise MarkerDrivenError("a unit pose is missing in a kept frame; the trial loader should have cut it")
        return cls(
            t_start=float(t[0]),
            t_end=float(t[-1]),
            _position=make_interp_spline(t, w_T[:, :3, 3], k=5, axis=0),
            _rotation=RotationSpline(t, Rotation.from_matrix(w_T[:, :3, :3])),
        )

    def poses(self, t: np.ndarray) -> np.ndarray:
        """``w_T`` (N, 4, 4) at ``t``."""
        t = np.asarray(t, dtype=float)
        T = np.tile(np.eye(4), (t.size, 1, 1))
        T[:, :3, :3] = self._rotation(t).as_matrix()
        T[:, :3, 3] = self._position(t)
        return T

    def kinematics(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pose, world velocity and acceleration of the origin, body angular velocity and acceleration."""
        t = np.asarray(t, dtype=float)
        return (
            self.poses(t),
            self._position.derivative(1)(t),
            self._position.derivative(2)(t),
            np.atleast_2d(self._rotation(t, 1)),
            np.atleast_2d(self._rotation(t, 2)),
        )


def unit_truth_from_trajectory(trajectory: PoseTrajectory, unit_T_imu: np.ndarray, t: np.ndarray) -> UnitTruth:
    """True pose and noise-free IMU signals of a unit moving along ``trajectory`` (module docstring, step 2)."""
    w_T_unit, v_unit, a_unit, w_body, alpha_body = trajectory.kinematics(t)
    R_u = w_T_unit[:, :3, :3]
    R_ui, r = unit_T_imu[:3, :3], unit_T_imu[:3, 3]
    local_acc = np.cross(alpha_body, r) + np.cross(w_body, np.cross(w_body, r))
    a_imu = a_unit + np.einsum("nij,nj->ni", R_u, local_acc)
    w_T_imu = w_T_unit @ unit_T_imu
    R_imu = w_T_imu[:, :3, :3]
    return UnitTruth(
        w_T_unit=w_T_unit,
        gyro=w_body @ R_ui,  # R_uiᵀ ω_u, row-wise
        specific_force=np.einsum("nji,nj->ni", R_imu, a_imu - GRAVITY),
        w_T_imu=w_T_imu,
        w_v_imu=v_unit + np.einsum("nij,nj->ni", R_u, np.cross(w_body, r)),
    )


def _axis(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def unit_frame_poses(trial: MocapTrial, frame: UnitFrame, segment_R_unit: np.ndarray) -> np.ndarray:
    """``w_T_unit`` (N, 4, 4) of a unit on a frame of the trial's markers.

    The frame's axes are (forward, up, right), like a segment frame of the model, and
    the unit is turned in it as gaitsam's default subject turns it in its segment
    (``segment_R_unit``: its markers facing backwards, the heels' tilted upwards).
    """
    look = trial.lookup()
    origin = look.point(frame.origin)
    x = _axis(look.point(frame.forward[0]), look.point(frame.forward[1]))
    if frame.up is not None:
        hint = _axis(look.point(frame.up[0]), look.point(frame.up[1]))
        y = hint - np.sum(hint * x, axis=1, keepdims=True) * x
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        z = np.cross(x, y)
    else:
        hint = _axis(look.point(frame.right[0]), look.point(frame.right[1]))
        z = hint - np.sum(hint * x, axis=1, keepdims=True) * x
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)
    T = np.tile(np.eye(4), (origin.shape[0], 1, 1))
    T[:, :3, :3] = R @ segment_R_unit
    T[:, :3, 3] = origin + R @ np.asarray(frame.offset)
    return T


def mean_placement(w_T_segment: np.ndarray, w_T_unit: np.ndarray) -> np.ndarray:
    """The unit's mean pose on its segment, ``mean_k (w_T_segment_k)⁻¹ w_T_unit_k`` (chordal rotation mean)."""
    seg_T_unit = np.linalg.inv(w_T_segment) @ w_T_unit
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix(seg_T_unit[:, :3, :3]).mean().as_matrix()
    T[:3, 3] = seg_T_unit[:, :3, 3].mean(axis=0)
    return T


class MarkerDrivenSimulator:
    """Builds a session from a marker trial, one :class:`SimConfig` and a seed.

    Attributes (after :meth:`simulate`)
    -----------------------------------
    trial_ : MocapTrial
    marker_model_ : MarkerModel
        The scaled model and its placed markers.
    reference_ : KinematicsFit
        The same-model reference (the session's truth), with its residuals.
    true_subject_, subject_ : Subject
        The scaled subject with the units' mean placement; the calibrated one.
    unit_frames_ : dict of str to UnitFrame
        The frame each unit rides on.
    trajectories_ : dict of str to PoseTrajectory
    """

    def __init__(self, config: SimConfig, *, seed: int = 1) -> None:
        self.config = config
        self.seed = int(seed)

    def simulate(
        self,
        trial: str | Path | MocapTrial,
        *,
        static: str | Path | None = None,
        marker_set: str | None = None,
        marker_sets: str | Path | None = None,
        hjc_method: str = "harrington",
        cutoff_hz: float = 6.0,
        belt_speed: float | None = None,
        name: str | None = None,
    ) -> Session:
        """The session of ``trial`` (a path or a loaded :class:`MocapTrial`); see the module docstring."""
        cfg, seed = self.config, self.seed
        if not isinstance(trial, MocapTrial):
            trial = load_mocap_trial(
                trial, marker_set=marker_set, marker_sets=marker_sets, cutoff_hz=cutoff_hz, belt_speed=belt_speed
            )
        self.trial_ = trial
        self.marker_model_ = self._marker_model(trial, static, marker_sets, hjc_method, cutoff_hz)
        fit = MultibodyKinematics(self.marker_model_).fit(trial.t, trial.markers).fit_
        self.reference_ = fit
        lookup = trial.lookup()
        defaults = default_units()
        poses, self.unit_frames_, self.trajectories_ = {}, {}, {}
        for unit in UNIT_NAMES:
            frame = unit_frame(trial.marker_set, lookup, unit)
            if frame is None:
                raise MarkerDrivenError(
                    f"{trial.source}: no markers for the {unit} unit in set {trial.marker_set.name!r}"
                )
            self.unit_frames_[unit] = frame
            poses[unit] = unit_frame_poses(trial, frame, defaults[unit].segment_T_unit[:3, :3])
            self.trajectories_[unit] = PoseTrajectory.fit(trial.t, poses[unit])
        self.true_subject_ = self._true_subject(fit, poses, defaults)
        self.subject_ = calibrated_subject(self.true_subject_, cfg.calibration, _rng(seed, "calibration"))
        model = LowerLimbModel(self.true_subject_)

        duration = trial.duration
        rate = cfg.imu.rate_hz
        t_imu = np.arange(int(np.floor(duration * rate)) + 1) / rate
        t_imu = t_imu[t_imu <= duration]
        sensors: dict[str, np.ndarray] = {}
        truths = {
            unit: unit_truth_from_trajectory(self.trajectories_[unit], self.true_subject_.units[unit].unit_T_imu, t_imu)
            for unit in UNIT_NAMES
        }
        imu = imu_streams(cfg, seed, t_imu, truths, sensors)

        def poses_at(t: np.ndarray) -> dict[str, np.ndarray]:
            t = np.clip(t, 0.0, duration)
            return {unit: self.trajectories_[unit].poses(t) for unit in UNIT_NAMES}

        def joint_centres_at(t: np.ndarray) -> dict[str, np.ndarray]:
            Q = np.column_stack([np.interp(t, fit.t, fit.q[:, j]) for j in range(fit.q.shape[1])])
            return {p: model.point_positions_batch(Q, p) for p in LIMB_POINTS}

        markers, cameras, reported_offset = marker_observations(
            cfg, seed, duration, model, poses_at, joint_centres_at, sensors
        )
        sensors.update(self._reference_truth(trial, fit))
        sensors["belt_speed"] = np.asarray(trial.belt_speed)
        sensors["imu_to_camera_offset"] = np.asarray(cfg.clock.imu_to_camera_offset)
        sensors["clock_drift_ppm"] = np.asarray(cfg.clock.drift_ppm)
        strikes = [time for side, label, time in trial.events if side == "r" and label == "Foot Strike"]
        sensors["right_heel_strikes"] = np.asarray(sorted(strikes), dtype=float)
        summary = fit.summary()
        source = Path(trial.source)
        metadata = {
            "name": name or f"markers_{source.stem}_{cfg.name}_seed{seed}",
            "description": (
                f"{trial.duration:.2f} s of real motion from {source.name} (marker set {trial.marker_set.name}), "
                f"sensors of preset {cfg.name}, seed {seed}; truth: multibody kinematics of the same model"
            ),
            "simulated": True,
            "marker_driven": True,
            "preset": cfg.name,
            "seed": seed,
            "duration": float(duration),
            "motion_source": str(source),
            "static_trial": str(static) if static is not None else "",
            "marker_set": trial.marker_set.name,
            "overground": bool(trial.overground),
            "trial_start_time": trial.start_time,
            "trial_notes": list(trial.notes),
            "units_from": {unit: ", ".join(dict.fromkeys(f.points())) for unit, f in self.unit_frames_.items()},
            "reference": "multibody kinematics optimisation of the 18-DoF model on the trial's markers",
            "reference_rms_mm": summary["rms_mm"],
            "reference_max_mm": summary["max_mm"],
            "reference_markers": summary["markers"],
            "scaling": _toml_safe(self.marker_model_.report),
            "hjc_method": hjc_method,
            "cutoff_hz": float(cutoff_hz),
            "imu_stream": cfg.imu.stream,
            "sim_config": cfg.to_dict(),
        }
        return Session(
            imu=imu,
            markers=markers,
            subject=self.subject_,
            truth=SessionTruth(t=fit.t, q=fit.q, subject=self.true_subject_, sensors=sensors),
            metadata=metadata,
            belt_speed=trial.belt_speed,
            cameras=cameras,
            imu_to_camera_offset=reported_offset,
        )

    # ------------------------------------------------------------------ stages
    def _marker_model(self, trial: MocapTrial, static, marker_sets, hjc_method: str, cutoff_hz: float) -> MarkerModel:
        """Scale the model and place the markers, from the static trial when there is one."""
        template = Subject()
        if static is None:
            return calibrate_marker_model(trial.markers, trial.marker_set, hjc_method=hjc_method, template=template)
        standing = load_mocap_trial(
            static,
            marker_set=trial.marker_set.name,
            marker_sets=marker_sets,
            cutoff_hz=cutoff_hz,
            lab_rotation=trial.R0_R_lab,
            belt_speed=0.0,
            min_duration_s=0.2,
        )
        return calibrate_marker_model(
            standing.markers, trial.marker_set, static=True, hjc_method=hjc_method, template=template
        )

    def _true_subject(self, fit: KinematicsFit, poses: dict[str, np.ndarray], defaults: dict) -> Subject:
        """The scaled subject with every unit at its mean pose on its segment over the trial."""
        subject = copy.deepcopy(self.marker_model_.subject)
        subject.units = copy.deepcopy(defaults)
        subject.name = f"{Path(self.trial_.source).stem}_reference"
        model = LowerLimbModel(subject)
        for unit in UNIT_NAMES:
            segment = subject.units[unit].segment
            subject.units[unit].segment_T_unit = mean_placement(model.frame_poses_batch(fit.q, segment), poses[unit])
        subject.validate("marker-driven session")
        return subject

    @staticmethod
    def _reference_truth(trial: MocapTrial, fit: KinematicsFit) -> dict[str, np.ndarray]:
        out = {"reference__residual": fit.residual, "reference__labels": np.asarray(fit.labels)}
        for name, values in trial.angles.items():
            out[f"pig__{name}"] = values
        return out


def _toml_safe(value):
    """``value`` with None dropped and numpy scalars as floats (session metadata is TOML)."""
    if isinstance(value, dict):
        return {str(k): _toml_safe(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_toml_safe(v) for v in value if v is not None]
    if isinstance(value, np.generic):
        return value.item()
    return value


def simulate_from_markers(
    trial: str | Path,
    preset: str | Path | SimConfig = "paper2021",
    *,
    seed: int = 1,
    static: str | Path | None = None,
    marker_set: str | None = None,
    marker_sets: str | Path | None = None,
    belt_speed: float | None = None,
    name: str | None = None,
) -> Session:
    """A session driven by the marker trial ``trial`` with the sensors of ``preset`` (module docstring)."""
    simulator = MarkerDrivenSimulator(load_preset(preset), seed=seed)
    return simulator.simulate(
        trial, static=static, marker_set=marker_set, marker_sets=marker_sets, belt_speed=belt_speed, name=name
    )
