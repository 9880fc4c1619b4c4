"""The calibration recordings a lab makes for one simulated subject (paper Sec. II.B), end to end.

For a simulated trial (a :class:`~gaitsam.sim.simulate.Simulator` after ``simulate``) this
writes the recordings the lab would make before that trial, through the *same* cameras
(true and calibrated extrinsics), clocks, IMUs (their true intrinsics) and soft tissue as the
trial, with noise on what is measured only: palpation and pointing of the landmarks, the
cameras' corner noise and flips, the IMUs' noise, soft-tissue artefact, postural sway, and
how well the subject follows the instructions.  ``gaitsam calibrate`` then estimates the
subject from them (``docs/calibration.md``), and the result replaces the statistical
perturbation of the preset's ``[calibration]`` section.

A recording folder holds::

    template.toml          the nominal unit design (what the lab knows before calibrating)
    imu_<unit>.csv         still, then static orientations (Tedaldi 2014)   -> calibrate imu
    wave_<unit>/           the unit waved in view                          -> calibrate unit --dynamic
    bracelet_<unit>/       the unit held in static poses, all markers seen -> calibrate unit --static
    wand_pivot.csv         the wand pivoted about a dimple                 -> calibrate wand
    static_<k>/            the subject standing still, feet flat on the floor ...
    landmarks_<k>.csv      ... while the 11 landmarks are pointed with the wand -> calibrate subject
    hip_r/, hip_l/         standing on one leg, the other moved from the hip, knee straight
                           (functional hip joint centre)               -> calibrate subject --hjc functional
    truth.toml, truth.npz  what each step should find (for benchmarks and tests only)

Every random draw comes from its own stream ``default_rng([seed, 20, stage, ...])``, apart
from the simulator's own streams, so that switching one noise source off leaves the others'
draws unchanged.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
import tomli_w
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaitsam.calibration.anatomy import FOOT_FLAT_DEFINITION, FOOT_LANDMARK_NAMES, LANDMARK_NAMES, foot_flat_residual
from gaitsam.calibration.landmarks import WAND_COLUMNS
from gaitsam.conventions import (
    COORDINATE_INDEX,
    DEG2RAD,
    GRAVITY,
    MARKER_ROLES,
    N_DOF,
    UNIT_NAMES,
    pose_matrix,
    pose_to_position_quat,
)
from gaitsam.io.atomic import atomic_directory, atomic_write_text
from gaitsam.io.tables import format_floats, format_ints, write_csv
from gaitsam.model import LowerLimbModel
from gaitsam.session import IMU_COLUMNS, ImuStream, MarkerObservations, Session
from gaitsam.sim.calibration_recordings import CalibrationProtocolConfig, _minimum_jerk, multipose_motion
from gaitsam.sim.cameras import capture_times, observe_marker, occluded_by_limbs
from gaitsam.sim.imu import SensorIntrinsics, simulate_sensor
from gaitsam.sim.noise import SmoothNoise
from gaitsam.sim.sensors import unit_poses, unit_truth
from gaitsam.subject import Subject, default_units

_STAGE = {
    "multipose": 1,
    "wave": 2,
    "bracelet": 3,
    "posture": 4,
    "sway": 5,
    "palpation": 6,
    "pointing": 7,
    "wand": 8,
    "hip": 9,
    "cameras": 10,
    "imu": 11,
    "sta": 12,
}


@dataclass
class CalibrationRecordings:
    """Where :func:`record_calibration` wrote each recording, and the truth of each step."""

    folder: Path
    template: Path
    imu: dict[str, Path]
    wave: dict[str, Path]
    bracelet: dict[str, Path]
    wand_pivot: Path
    static: list[Path]
    landmarks: list[Path]
    hip: dict[str, Path]
    truth: dict = field(default_factory=dict)

    @classmethod
    def load(cls, folder: str | Path) -> CalibrationRecordings:
        """The recordings of a folder written by :func:`record_calibration`, with their truth."""
        folder = Path(folder)
        doc = tomllib.loads((folder / "truth.toml").read_text(encoding="utf-8"))
        k = int(doc["static_postures"])
        with np.load(folder / "truth.npz") as z:
            arrays = {name: z[name] for name in z.files}
        return cls(
            folder=folder,
            template=folder / "template.toml",
            imu={u: folder / f"imu_{u}.csv" for u in UNIT_NAMES},
            wave={u: folder / f"wave_{u}" for u in UNIT_NAMES},
            bracelet={u: folder / f"bracelet_{u}" for u in UNIT_NAMES},
            wand_pivot=folder / "wand_pivot.csv",
            static=[folder / f"static_{i}" for i in range(k)],
            landmarks=[folder / f"landmarks_{i}.csv" for i in range(k)],
            hip={s: folder / f"hip_{s}" for s in ("r", "l")},
            truth={**doc, "arrays": arrays},
        )


# ============================================================================ motions
@dataclass
class RigidMotion:
    """A hand-held unit or wand: ``w_R(t) = R_0 Exp(φ(t))`` or poses held then moved.

    :meth:`evaluate` gives the world rotation, position, body angular velocity and
    acceleration, and the world acceleration of the origin, all exact (closed-form sinusoids
    or minimum-jerk steps; the angular acceleration of the waving motion by a central
    difference of the closed-form rate, error below 1e-8).
    """

    kind: str  # "wave" or "holds"
    R0: np.ndarray = field(default_factory=lambda: np.eye(3))
    p0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rot: tuple = ()  # wave: (amplitudes, frequencies, phases) each (3, K)
    pos: tuple = ()
    poses: list = field(default_factory=list)  # holds: [(R, p)]
    hold_s: float = 0.5
    move_s: float = 0.5

    @property
    def duration(self) -> float:
        if self.kind == "holds":
            return len(self.poses) * self.hold_s + (len(self.poses) - 1) * self.move_s
        return float("inf")

    def evaluate(self, t: np.ndarray):
        t = np.asarray(t, dtype=float)
        return self._wave(t) if self.kind == "wave" else self._holds(t)

    @staticmethod
    def _sines(terms: tuple, t: np.ndarray, order: int) -> np.ndarray:
        amp, freq, phase = terms
        w = 2.0 * np.pi * freq
        arg = w[None] * t[:, None, None] + phase[None] + order * np.pi / 2.0
        return np.sum(amp[None] * w[None] ** order * np.sin(arg), axis=2)

    def _omega(self, t: np.ndarray) -> np.ndarray:
        phi, rate = self._sines(self.rot, t, 0), self._sines(self.rot, t, 1)
        # Body angular velocity of R0·Exp(φ): ω = Jr(φ) φ̇ (pin.Jexp3 is the right Jacobian).
        return np.array([pin.Jexp3(p) @ r for p, r in zip(phi, rate)])

    def _wave(self, t: np.ndarray):
        phi = self._sines(self.rot, t, 0)
        R = np.einsum("ij,njk->nik", self.R0, Rotation.from_rotvec(phi).as_matrix())
        p = self.p0 + self._sines(self.pos, t, 0)
        a = self._sines(self.pos, t, 2)
        h = 1e-5
        alpha = (self._omega(t + h) - self._omega(t - h)) / (2 * h)
        return R, p, self._omega(t), alpha, a

    def _holds(self, t: np.ndarray):
        period = self.hold_s + self.move_s
        k = np.clip(np.floor(t / period).astype(int), 0, len(self.poses) - 1)
        tau = np.clip((t - k * period - self.hold_s) / self.move_s, 0.0, 1.0)
        moving = (tau > 0) & (k < len(self.poses) - 1)
        tau = np.where(moving, tau, 0.0)
        s, ds = _minimum_jerk(tau)
        dds = 60 * tau - 180 * tau**2 + 120 * tau**3
        n = t.size
        R, p = np.empty((n, 3, 3)), np.empty((n, 3))
        omega, alpha, a = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        for i in range(n):
            Rk, pk = self.poses[k[i]]
            if not moving[i]:
                R[i], p[i] = Rk, pk
                continue
            Rn, pn = self.poses[k[i] + 1]
            theta = Rotation.from_matrix(Rk.T @ Rn).as_rotvec()
            R[i] = Rk @ Rotation.from_rotvec(s[i] * theta).as_matrix()
            p[i] = pk + s[i] * (pn - pk)
            omega[i] = ds[i] / self.move_s * theta
            alpha[i] = dds[i] / self.move_s**2 * theta
            a[i] = dds[i] / self.move_s**2 * (pn - pk)
        return R, p, omega, alpha, a


def imu_signals(motion: RigidMotion, t: np.ndarray, unit_T_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True specific force and angular rate in the IMU frame of a rigidly moved unit.

    ``p̈_imu = p̈ + R (α × r + ω × (ω × r))``, ``f = (R R_ui)ᵀ (p̈_imu − g)``, ``Ω = R_uiᵀ ω``.
    """
    R, _, omega, alpha, a = motion.evaluate(t)
    R_ui, r = unit_T_imu[:3, :3], unit_T_imu[:3, 3]
    local = np.cross(alpha, r) + np.cross(omega, np.cross(omega, r))
    acc_imu = a + np.einsum("nij,nj->ni", R, local)
    f = np.einsum("ji,nkj,nk->ni", R_ui, R, acc_imu - GRAVITY)
    return f, omega @ R_ui


@dataclass
class PostureMotion:
    """Joint coordinates ``q(t) = q_0 + Σ sinusoids + smooth noise``, with exact q̇ and q̈.

    ``terms`` maps a coordinate index to (amplitude, frequency Hz, phase) triples; ``noise``
    adds ``gain @ n(t)`` of each :class:`SmoothNoise` ``n`` to the coordinates ``index``
    (entries ``(n, index, gain)``); ``knee_coupling`` makes the knee
    of ``side`` flex by that fraction of its hip flexion above the standing posture.
    """

    q0: np.ndarray
    terms: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)
    noise: list[tuple[SmoothNoise, np.ndarray, np.ndarray]] = field(default_factory=list)
    knee_coupling: tuple[str, float] | None = None

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        out = [np.tile(self.q0, (t.size, 1)), np.zeros((t.size, N_DOF)), np.zeros((t.size, N_DOF))]
        for j, triples in self.terms.items():
            for amp, f, ph in triples:
                w = 2 * np.pi * f
                out[0][:, j] += amp * np.sin(w * t + ph)
                out[1][:, j] += amp * w * np.cos(w * t + ph)
                out[2][:, j] -= amp * w * w * np.sin(w * t + ph)
        for noise, index, gain in self.noise:
            for order in range(3):
                out[order][:, index] += noise(t, order) @ gain.T
        if self.knee_coupling is not None:
            side, c = self.knee_coupling
            hip, knee = COORDINATE_INDEX[f"hip_flexion_{side}"], COORDINATE_INDEX[f"knee_angle_{side}"]
            for order in range(3):
                rise = out[order][:, hip] - (self.q0[hip] if order == 0 else 0.0)
                out[order][:, knee] -= c * rise  # OpenSim sign: flexion is negative
        return out[0], out[1], out[2]


class _StandingArtefact:
    """The soft-tissue artefact of a unit while standing: the joint-angle part of the trial's
    model at the standing posture, the random part frozen at one instant."""

    def __init__(self, artefact, t0: float) -> None:
        self.a = artefact
        self.n0 = artefact.noise(np.array([t0]), 0)[0]

    def evaluate(self, t, q, v, a):
        d0 = (q[:, self.a.drivers] - self.a.centre) @ self.a.gain.T + self.n0
        return d0, v[:, self.a.drivers] @ self.a.gain.T, a[:, self.a.drivers] @ self.a.gain.T


class _ShiftedArtefact:
    """The trial's artefact model with its random part at ``t + t0`` (another stretch of time)."""

    def __init__(self, artefact, t0: float) -> None:
        self.a, self.t0 = artefact, t0

    def evaluate(self, t, q, v, a):
        return self.a.evaluate(np.asarray(t) + self.t0, q, v, a)


# ============================================================================ the recorder
class CalibrationRecorder:
    """Write every calibration recording of one simulated subject.

    Parameters
    ----------
    simulator : Simulator
        After :meth:`~gaitsam.sim.simulate.Simulator.simulate`: its true subject, model,
        soft-tissue artefact and configuration are the subject's.
    session : Session
        The simulated trial: its calibrated camera poses and IMU truth are reused.
    protocol : CalibrationProtocolConfig, optional
        Default: the simulator preset's ``calibration_protocol``.
    """

    def __init__(self, simulator, session: Session, protocol: CalibrationProtocolConfig | None = None) -> None:
        self.sim = simulator
        self.session = session
        self.cfg = simulator.config
        self.protocol = protocol if protocol is not None else self.cfg.calibration_protocol
        self.seed = int(simulator.seed)
        self.truth_subject: Subject = simulator.true_subject_
        self.model: LowerLimbModel = simulator.model_
        self.template = _nominal_template(self.truth_subject)
        sensors = session.truth.sensors
        self.intrinsics = {
            u: {
                s: SensorIntrinsics(M=np.asarray(sensors[f"{u}__{s}_M"]), b=np.asarray(sensors[f"{u}__{s}_b"]))
                for s in ("acc", "gyro")
            }
            for u in UNIT_NAMES
        }
        self.cameras = []
        for cam_cfg in self.cfg.cameras:
            w_T_true = cam_cfg.w_T_camera()
            self.cameras.append(
                (cam_cfg, cam_cfg.camera(w_T_true), w_T_true, np.asarray(session.cameras[cam_cfg.name]))
            )
        self.q_mean = np.asarray(session.truth.q).mean(axis=0)

    def _rng(self, stage: str, *extra: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 20, _STAGE[stage], *extra])

    # ------------------------------------------------------------------ entry point
    def record(self, folder: str | Path) -> CalibrationRecordings:
        """Write all recordings into ``folder``, which must not exist.  The folder is built aside
        and renamed into place when complete: an interrupted run leaves nothing that looks done."""
        target = Path(folder)
        if target.exists():
            raise FileExistsError(f"{target}: exists; give a new folder for the calibration recordings")
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_directory(target, overwrite=False) as folder:
            self._record_into(folder)
        return CalibrationRecordings.load(target)

    def _record_into(self, folder: Path) -> None:
        self.template.save(folder / "template.toml")
        truth: dict = {"seed": self.seed, "preset": self.cfg.name, "static_postures": self.protocol.static_postures}
        arrays: dict[str, np.ndarray] = {}
        imu, wave, bracelet = {}, {}, {}
        for u, unit in enumerate(UNIT_NAMES):
            imu[unit] = self._multipose(u, unit, folder / f"imu_{unit}.csv")
            wave[unit] = self._wave(u, unit, folder / f"wave_{unit}")
            bracelet[unit] = self._bracelet(u, unit, folder / f"bracelet_{unit}")
            placement = self.truth_subject.units[unit]
            for name in ("unit_T_imu", "unit_T_left", "unit_T_right", "segment_T_unit"):
                arrays[f"{unit}__{name}"] = np.asarray(getattr(placement, name))
            for s in ("acc", "gyro"):
                arrays[f"{unit}__{s}_M"] = self.intrinsics[unit][s].M
                arrays[f"{unit}__{s}_b"] = self.intrinsics[unit][s].b
        tip = self._wand_tip()
        arrays["wand_tip"] = tip
        self._pivot(folder / "wand_pivot.csv", tip)
        bias = self._palpation_bias()
        statics, landmarks = [], []
        for k in range(self.protocol.static_postures):
            statics.append(folder / f"static_{k}")
            landmarks.append(folder / f"landmarks_{k}.csv")
            arrays.update(self._static(k, statics[-1], landmarks[-1], tip, bias))
        hip = {}
        for s, side in enumerate(("r", "l")):
            hip[side] = folder / f"hip_{side}"
            arrays.update(self._hip(s, side, hip[side]))
        clock = self.cfg.clock
        truth.update(
            {
                "imu_to_camera_offset": float(clock.imu_to_camera_offset),
                "clock_drift_ppm": float(clock.drift_ppm),
                "true_subject": self.truth_subject.to_dict(),
                "foot_flat": FOOT_FLAT_DEFINITION,
            }
        )
        atomic_write_text(folder / "truth.toml", tomli_w.dumps(_plain(truth)))
        with open(folder / "truth.npz", "wb") as f:
            np.savez_compressed(f, **arrays)

    # ------------------------------------------------------------------ camera observations
    def _observe(
        self, duration: float, stage: int, poses_at, *, blur: bool = True, limbs_at=None
    ) -> tuple[MarkerObservations, np.ndarray]:
        """Every camera's marker rows for markers whose poses ``poses_at(t)`` gives as
        ``{(unit, role, marker_id, size): (N, 4, 4)}``; ``limbs_at(t)`` optional occluders per unit.
        Returns the observations and the true capture time of each row."""
        from gaitsam.sim.simulate import _assemble_markers

        cfg = self.cfg
        clock = cfg.clock
        half = 0.5 * cfg.markers.exposure_time if blur else 0.0
        rows: list[dict] = []
        for c, (cam_cfg, camera, w_T_true, w_T_est) in enumerate(self.cameras):
            rng = self._rng("cameras", stage, c)
            capture = capture_times(cam_cfg, cfg.markers, duration, clock.imu_to_camera_offset, rng, clock.drift_ppm)
            now = poses_at(capture.t_true)
            exposure = (poses_at(capture.t_true - half), poses_at(capture.t_true + half)) if half > 0 else None
            limbs = limbs_at(capture.t_true) if limbs_at is not None else {}
            for r, (key, W) in enumerate(now.items()):
                unit, role, marker_id, size = key
                occluded = None
                if limbs.get(unit):
                    occluded = occluded_by_limbs(w_T_true[:3, 3], W[:, :3, 3], limbs[unit], cfg.markers.limb_radius)
                got = observe_marker(
                    camera,
                    w_T_true,
                    w_T_est,
                    W,
                    size,
                    cfg.markers,
                    self._rng("cameras", stage, c, r + 1),
                    None if exposure is None else (exposure[0][key], exposure[1][key]),
                    occluded,
                )
                rows.append(
                    {
                        "camera": camera.name,
                        "unit": unit,
                        "role": role,
                        "marker_id": marker_id,
                        "t": capture.t_recorded[got.index],
                        "frame": capture.frame[got.index],
                        "t_true": capture.t_true[got.index],
                        "obs": got,
                        "w_T_true": W[got.index],
                        "blur_px": got.blur_px[got.index],
                    }
                )
        markers, truth = _assemble_markers(rows)
        return markers, truth.get("markers__t_true", np.zeros(0))

    def _unit_marker_poses(self, unit: str, w_T_unit: np.ndarray) -> dict:
        placement = self.truth_subject.units[unit]
        return {
            (unit, role, placement.marker_ids[role], placement.marker_size): w_T_unit @ placement.unit_T_marker(role)
            for role in MARKER_ROLES
        }

    def _raw_imu(self, unit: str, t: np.ndarray, f: np.ndarray, omega: np.ndarray, stage: int) -> ImuStream:
        imu = self.cfg.imu
        u = UNIT_NAMES.index(unit)
        acc = simulate_sensor(
            f, imu.rate_hz, imu.accelerometer, self._rng("imu", stage, u, 0), self.intrinsics[unit]["acc"]
        )
        gyro = simulate_sensor(
            omega, imu.rate_hz, imu.gyroscope, self._rng("imu", stage, u, 1), self.intrinsics[unit]["gyro"]
        )
        return ImuStream(t=t, acc=acc.raw, gyro=gyro.raw)

    def _save(self, folder: Path, imu: dict[str, ImuStream], markers: MarkerObservations, kind: str, **meta) -> Path:
        session = Session(
            imu=imu,
            markers=markers,
            subject=self.template,
            metadata={
                "name": folder.name,
                "description": f"simulated calibration recording: {kind}",
                "simulated": True,
                "recording": kind,
                "imu_stream": "raw",
                "seed": self.seed,
                **meta,
            },
            cameras={name: pose for name, pose in self.session.cameras.items()},
        )
        return session.save(folder, overwrite=False)

    # ------------------------------------------------------------------ per-unit recordings
    def _multipose(self, u: int, unit: str, path: Path) -> Path:
        rate = self.cfg.imu.rate_hz
        t, f, omega, _ = multipose_motion(
            self._rng("multipose", u), n_poses=self.protocol.multipose_poses, rate_hz=rate
        )
        stream = self._raw_imu(unit, t, f, omega, 0)
        columns = [format_floats(stream.t)]
        columns += [format_floats(stream.acc[:, k]) for k in range(3)]
        columns += [format_floats(stream.gyro[:, k]) for k in range(3)]
        write_csv(path, IMU_COLUMNS, columns)
        return path

    def _wave(self, u: int, unit: str, folder: Path) -> Path:
        rng = self._rng("wave", u)
        duration = self.protocol.wave_s
        # About 1.4 m in front of the cameras, facing them, turned ±20-40° about all three
        # axes at up to ~3 rad/s and moved a few centimetres by the hand.
        motion = RigidMotion(
            kind="wave",
            R0=_facing_cameras(),
            p0=np.array([-0.6, 0.6, 0.0]) + rng.uniform(-0.1, 0.1, 3),
            rot=(rng.uniform(0.08, 0.2, (3, 3)), rng.uniform(0.3, 1.2, (3, 3)), rng.uniform(0, 2 * np.pi, (3, 3))),
            pos=(rng.uniform(0.01, 0.04, (3, 2)), rng.uniform(0.2, 0.8, (3, 2)), rng.uniform(0, 2 * np.pi, (3, 2))),
        )
        return self._rigid_recording(unit, motion, duration, folder, stage=100 + u, kind="wave")

    def _bracelet(self, u: int, unit: str, folder: Path) -> Path:
        rng = self._rng("bracelet", u)
        p = self.protocol
        poses = []
        for _ in range(p.bracelet_poses):
            # Face-on enough for the side markers (turned 40° outwards) to be seen too.
            R = (
                _facing_cameras()
                @ Rotation.from_euler(
                    "xyz", [rng.uniform(-25, 25), rng.uniform(-8, 8), rng.uniform(-30, 30)], degrees=True
                ).as_matrix()
            )
            poses.append((R, np.array([-0.6, 0.6, 0.0]) + rng.uniform([-0.2, -0.2, -0.3], [0.2, 0.2, 0.3])))
        motion = RigidMotion(kind="holds", poses=poses, hold_s=p.bracelet_hold_s, move_s=p.bracelet_move_s)
        return self._rigid_recording(unit, motion, motion.duration, folder, stage=200 + u, kind="bracelet")

    def _rigid_recording(self, unit: str, motion: RigidMotion, duration: float, folder: Path, *, stage: int, kind: str):
        rate = self.cfg.imu.rate_hz
        t = np.arange(int(np.floor(duration * rate))) / rate
        placement = self.truth_subject.units[unit]
        f, omega = imu_signals(motion, t, placement.unit_T_imu)
        imu = {unit: self._raw_imu(unit, t, f, omega, stage)}

        def poses_at(tc: np.ndarray) -> dict:
            R, p, *_ = motion.evaluate(tc)
            W = np.zeros((tc.size, 4, 4))
            W[:, :3, :3], W[:, :3, 3], W[:, 3, 3] = R, p, 1.0
            return self._unit_marker_poses(unit, W)

        markers, _ = self._observe(duration, stage, poses_at)
        return self._save(folder, imu, markers, kind, unit=unit)

    # ------------------------------------------------------------------ wand
    def _wand_tip(self) -> np.ndarray:
        """The tip in the wand's marker frame: below the marker in its plane, 1 cm behind it."""
        return np.array([0.0, -self.protocol.wand_tip_length, -0.01])

    @staticmethod
    def _wand_rotation(name: str, rng: np.random.Generator) -> np.ndarray:
        """The wand's orientation while pointing ``name``: its marker faces the cameras and
        sits where they see it, below the pelvis landmarks, above and outside the leg ones."""
        side = 1.0 if name.endswith("_r") else -1.0 if name.endswith("_l") else 0.0
        if name in ("mid_psis", "asis_r", "asis_l"):
            d = np.array([0.0, -0.8, 0.6 * side])  # down (and out): the cameras look at 0.45 m
        elif name.startswith("medial"):
            d = np.array([0.0, 0.9, -0.4 * side])  # up and towards the midline
        else:
            d = np.array([0.0, 0.8, 0.6 * side])
        z = _facing_cameras()[:, 2] + rng.normal(0.0, 0.12, 3)  # facing both cameras, within ~10°
        z /= np.linalg.norm(z)
        y = d - (d @ z) * z
        y /= np.linalg.norm(y)
        return np.column_stack([np.cross(y, z), y, z])

    def _pivot(self, path: Path, tip: np.ndarray) -> Path:
        rng = self._rng("wand", 0)
        p = self.protocol
        pivot = np.array([-0.5, 0.4, 0.0])
        # The wand turned in a cone about the dimple, ±30°, at ~0.3 Hz.
        terms = (rng.uniform(0.25, 0.4, (3, 2)), rng.uniform(0.15, 0.4, (3, 2)), rng.uniform(0, 2 * np.pi, (3, 2)))
        terms[0][1] *= 0.3  # little turning about the wand's own axis
        motion = RigidMotion(
            kind="wave", R0=_facing_cameras(), rot=terms, pos=(np.zeros((3, 1)),) * 2 + (np.zeros((3, 1)),)
        )

        def poses_at(tc: np.ndarray) -> dict:
            R, *_ = motion.evaluate(tc)
            W = np.zeros((tc.size, 4, 4))
            W[:, :3, :3] = R
            W[:, :3, 3] = pivot - np.einsum("nij,j->ni", R, tip)
            W[:, 3, 3] = 1.0
            return {("wand", "wand", 0, p.wand_marker_size): W}

        obs, _ = self._observe(p.pivot_s, 300, poses_at)
        _write_wand_rows(path, obs, names=np.full(len(obs), ""), pointing=np.zeros(len(obs), dtype=int))
        return path

    # ------------------------------------------------------------------ the subject standing
    @property
    def landmark_names(self) -> tuple[str, ...]:
        return LANDMARK_NAMES + (FOOT_LANDMARK_NAMES if self.protocol.foot_landmarks else ())

    def _palpation_bias(self) -> dict[str, np.ndarray]:
        rng = self._rng("palpation")
        return {name: rng.normal(0.0, self.protocol.palpation_bias_std, 3) for name in self.landmark_names}

    def _landmark_local(self) -> dict[str, tuple[str, np.ndarray]]:
        """Each landmark's segment and position in it (the true subject's anatomy)."""
        s = self.session.truth.sensors
        pw, pd = float(s["anthropometry__pelvis_width"]), float(s["anthropometry__pelvis_depth"])
        height = float(s["anthropometry__height"])
        knee_w, ankle_w = 0.057 * height, 0.040 * height  # epicondylar and bimalleolar widths
        out = {
            "mid_psis": ("pelvis", np.array([-pd, 0.0, 0.0])),
            "asis_r": ("pelvis", np.array([0.0, 0.0, pw / 2])),
            "asis_l": ("pelvis", np.array([0.0, 0.0, -pw / 2])),
        }
        for side, lateral in (("r", 1.0), ("l", -1.0)):
            lf, lt = self.truth_subject.femur_length(side), self.truth_subject.tibia_length(side)
            out[f"lateral_epicondyle_{side}"] = (f"femur_{side}", np.array([0.0, -lf, lateral * knee_w / 2]))
            out[f"medial_epicondyle_{side}"] = (f"femur_{side}", np.array([0.0, -lf, -lateral * knee_w / 2]))
            out[f"lateral_malleolus_{side}"] = (f"tibia_{side}", np.array([0.0, -lt, lateral * ankle_w / 2]))
            out[f"medial_malleolus_{side}"] = (f"tibia_{side}", np.array([0.0, -lt, -lateral * ankle_w / 2]))
            out[f"posterior_calcaneus_{side}"] = (f"foot_{side}", self.truth_subject.heel_point(side))
            out[f"second_metatarsal_head_{side}"] = (f"foot_{side}", self.truth_subject.toe_point(side))
        return out

    def standing_posture(self, k: int) -> np.ndarray:
        """The k-th standing posture: the trial's mean pelvis tilt and hip rotation, thighs and
        shanks near vertical (a few degrees of knee flexion), both feet flat on the floor
        (:data:`FOOT_FLAT_DEFINITION`), the right heel on the floor."""
        rng = self._rng("posture", k)
        sd = self.protocol.posture_angle_std_deg * DEG2RAD
        q = np.zeros(N_DOF)
        tilt = self.q_mean[COORDINATE_INDEX["pelvis_tilt"]] + rng.normal(0.0, sd)
        lst = rng.normal(0.0, 0.5 * sd)
        q[COORDINATE_INDEX["pelvis_tilt"]] = tilt
        q[COORDINATE_INDEX["pelvis_list"]] = lst
        q[COORDINATE_INDEX["pelvis_rotation"]] = rng.normal(0.0, sd)
        q[COORDINATE_INDEX["pelvis_tx"]] = rng.normal(0.0, 0.02)
        q[COORDINATE_INDEX["pelvis_tz"]] = rng.normal(0.0, 0.02)
        for side, mirror in (("r", 1.0), ("l", -1.0)):
            # Sagittal: thigh inclination = pelvis tilt + hip flexion; frontal: the hip
            # adduction undoes the pelvis list (the left adduction axis is mirrored).
            q[COORDINATE_INDEX[f"hip_flexion_{side}"]] = rng.normal(0.0, sd) - tilt
            q[COORDINATE_INDEX[f"hip_adduction_{side}"]] = -mirror * lst + rng.normal(0.0, 0.75 * sd)
            rot = COORDINATE_INDEX[f"hip_rotation_{side}"]
            q[rot] = self.q_mean[rot] + rng.normal(0.0, 1.5 * sd)
            q[COORDINATE_INDEX[f"knee_angle_{side}"]] = -abs(3.0 * DEG2RAD + rng.normal(0.0, sd))
        for side in ("r", "l"):
            q = _feet_flat(self.model, q, side)
        ty = COORDINATE_INDEX["pelvis_ty"]
        q[ty] = 0.0
        q[ty] = -float(self.model.point_position(q, "heel_r")[1])
        return q

    def _sway(
        self, k: int, q0: np.ndarray, stance: tuple[str, ...] = ("r", "l")
    ) -> list[tuple[SmoothNoise, np.ndarray, np.ndarray]]:
        """Postural sway (0.05–0.5 Hz): the body leaning about the ankles, forwards by λ and
        sideways by μ = λ/2 RMS, hips and knees still, the feet kept on the floor.

        To first order the pelvis tilts by λ and moves by −h·λ (h its height above the
        ankles), lists by μ and moves sideways by h·μ, and the ankles (flexion −λ) and
        subtalar joints (−μ, mirrored on the left) of the ``stance`` legs keep those feet
        where they are.
        """
        std = self.protocol.sway_rotation_std_deg * DEG2RAD
        if std <= 0:
            return []
        h = float(self.model.frame_pose(q0, "pelvis")[1, 3] - self.model.point_position(q0, "ankle_centre_r")[1])
        names = ["pelvis_tilt", "pelvis_tx", "pelvis_list", "pelvis_tz"]
        # Tilting the pelvis by λ about Z swings a point h below it forwards by h·λ: the pelvis
        # moves back by h·λ to keep the ankles in place; listing by μ about X swings it by −h·μ
        # in Z.
        gain = [[1.0, 0.0], [-h, 0.0], [0.0, 1.0], [0.0, h]]
        for side in stance:
            mirror = 1.0 if side == "r" else -1.0
            names += [f"ankle_angle_{side}", f"subtalar_angle_{side}"]
            gain += [[-1.0, 0.0], [0.0, -mirror]]
        index = np.array([COORDINATE_INDEX[n] for n in names])
        noise = SmoothNoise.sample(self._rng("sway", k), np.array([std, 0.5 * std]), band_hz=(0.05, 0.5), channels=2)
        return [(noise, index, np.asarray(gain))]

    def _static(self, k: int, folder: Path, landmarks_path: Path, tip: np.ndarray, bias: dict) -> dict:
        p = self.protocol
        q0 = self.standing_posture(k)
        motion = PostureMotion(q0=q0, noise=self._sway(k, q0))
        local = self._landmark_local()
        schedule = [(name, i) for name in self.landmark_names for i in range(p.pointings)]
        starts = p.static_lead_s + np.arange(len(schedule)) * (p.pointing_hold_s + p.pointing_gap_s)
        duration = float(starts[-1] + p.pointing_hold_s + p.static_lead_s)
        artefacts = self.sim.artefacts_
        t0 = float(self._rng("sta", k).uniform(0.0, float(self.session.truth.t[-1])))
        sta = {u: (_StandingArtefact(artefacts[u], t0) if artefacts else None) for u in UNIT_NAMES}
        truth = self._subject_recording(motion, duration, folder, sta, stage=400 + k, kind="static", posture=k)
        # The wand on each landmark: palpation bias (fixed per landmark) + pointing error.
        rng_point, rng_wand = self._rng("pointing", k), self._rng("wand", 1, k)
        targets: dict[tuple[str, int], np.ndarray] = {}
        true_at: dict[str, list] = {name: [] for name in self.landmark_names}
        for (name, i), t_start in zip(schedule, starts):
            segment, point = local[name]
            t_mid = t_start + 0.5 * p.pointing_hold_s
            Q, _, _ = motion.evaluate(np.array([t_mid]))
            T_seg = self.model.segment_pose(Q[0], segment)
            true_at[name].append(T_seg[:3, :3] @ point + T_seg[:3, 3])
            # The palpation bias is fixed on the segment; the pointing error is each pointing's own.
            targets[(name, i)] = (segment, point + bias[name], rng_point.normal(0.0, p.pointing_std, 3))
        wand_R = {key: self._wand_rotation(key[0], rng_wand) for key in targets}

        def poses_at(tc: np.ndarray) -> dict:
            # The tip follows its landmark as the body sways; the wand is seen only while held on it.
            Q, _, _ = motion.evaluate(tc)
            W = np.full((tc.size, 4, 4), np.nan)
            for (name, i), t_start in zip(schedule, starts):
                on = (tc >= t_start) & (tc < t_start + p.pointing_hold_s)
                if not on.any():
                    continue
                segment, point, offset = targets[(name, i)]
                T_seg = self.model.frame_poses_batch(Q[on], segment)
                tip_world = np.einsum("nij,j->ni", T_seg[:, :3, :3], point) + T_seg[:, :3, 3] + offset
                R = wand_R[(name, i)]
                W[on] = pose_matrix(R, np.zeros(3))
                W[on, :3, 3] = tip_world - R @ tip
            return {("wand", "wand", 0, p.wand_marker_size): W}

        wand = self._observe_wand(duration, 500 + k, poses_at)
        # Rows are labelled by the pointing they fall in (the operator's click).
        obs, t_true = wand["obs"], wand["t_true"]
        label, pointing = np.full(len(obs), "", dtype=object), np.zeros(len(obs), dtype=int)
        for (name, i), t_start in zip(schedule, starts):
            sel = (t_true >= t_start) & (t_true < t_start + p.pointing_hold_s)
            label[sel] = name
            pointing[sel] = i
        keep = label != ""
        _write_wand_rows(landmarks_path, obs.select(np.flatnonzero(keep)), names=label[keep], pointing=pointing[keep])
        truth.update({f"static_{k}__q": q0, f"static_{k}__wand_tip": tip})
        for name, positions in true_at.items():
            truth[f"static_{k}__landmark__{name}"] = np.asarray(positions)
        return truth

    def _observe_wand(self, duration: float, stage: int, poses_at) -> dict:
        """Wand rows of every camera with their true capture times; between pointings the
        wand is parked out of view (NaN poses from ``poses_at``)."""

        def parked(tc):
            return {k: np.where(np.isfinite(v), v, _far_away()) for k, v in poses_at(tc).items()}

        obs, t_true = self._observe(duration, stage, parked, blur=False)
        return {"obs": obs, "t_true": t_true}

    def _subject_recording(
        self, motion: PostureMotion, duration: float, folder: Path, sta: dict, *, stage: int, kind: str, **meta
    ) -> dict:
        """The subject's units (IMU and markers) along ``motion``; returns the truth arrays."""
        rate = self.cfg.imu.rate_hz
        t = np.arange(int(np.floor(duration * rate))) / rate
        Q, V, A = motion.evaluate(t)
        imu = {}
        truth: dict[str, np.ndarray] = {}
        for unit in UNIT_NAMES:
            ut = unit_truth(self.model, unit, t, Q, V, A, sta[unit])
            imu[unit] = self._raw_imu(unit, t, ut.specific_force, ut.gyro, stage)
            truth[f"{folder.name}__{unit}__w_T_unit"] = ut.w_T_unit
        truth[f"{folder.name}__t"] = t
        truth[f"{folder.name}__q"] = Q

        def poses_at(tc: np.ndarray) -> dict:
            Qc, Vc, Ac = motion.evaluate(tc)
            out = {}
            for unit in UNIT_NAMES:
                out.update(self._unit_marker_poses(unit, unit_poses(self.model, unit, tc, Qc, sta[unit], Vc, Ac)))
            return out

        limbs_at = self._limbs if self.cfg.markers.limb_radius > 0 else None
        markers, _ = self._observe(
            duration, stage, poses_at, limbs_at=(lambda tc: limbs_at(motion, tc)) if limbs_at else None
        )
        self._save(folder, imu, markers, kind, **meta)
        return truth

    def _limbs(self, motion: PostureMotion, tc: np.ndarray) -> dict:
        Q, _, _ = motion.evaluate(tc)
        pts = {
            f"{j}_centre_{s}": self.model.point_positions_batch(Q, f"{j}_centre_{s}")
            for s in ("r", "l")
            for j in ("hip", "knee", "ankle")
        }
        out = {}
        for unit in ("heel_r", "heel_l"):
            o = "l" if unit.endswith("_r") else "r"
            out[unit] = [
                (pts[f"hip_centre_{o}"], pts[f"knee_centre_{o}"]),
                (pts[f"knee_centre_{o}"], pts[f"ankle_centre_{o}"]),
            ]
        return out

    # ------------------------------------------------------------------ functional hip
    def _hip(self, s: int, side: str, folder: Path) -> dict:
        """Standing on the other leg, ``side``'s leg moved from the hip in a Lissajous star
        (flexion–extension and abduction–adduction), the knee nearly straight."""
        p = self.protocol
        rng = self._rng("hip", s)
        q0 = self.standing_posture(10 + s)
        knee = COORDINATE_INDEX[f"knee_angle_{side}"]
        q0[knee] = -p.hip_knee_flexion_deg * DEG2RAD
        flex, add = COORDINATE_INDEX[f"hip_flexion_{side}"], COORDINATE_INDEX[f"hip_adduction_{side}"]
        rot = COORDINATE_INDEX[f"hip_rotation_{side}"]
        q0[add] -= (
            0.5 * p.hip_abduction_amplitude_deg * DEG2RAD
        )  # around a slightly abducted mean: clears the other leg
        terms = {
            flex: [(p.hip_flexion_amplitude_deg * DEG2RAD, rng.uniform(0.2, 0.3), rng.uniform(0, 2 * np.pi))],
            add: [(p.hip_abduction_amplitude_deg * DEG2RAD, rng.uniform(0.12, 0.18), rng.uniform(0, 2 * np.pi))],
            rot: [(5.0 * DEG2RAD, rng.uniform(0.08, 0.12), rng.uniform(0, 2 * np.pi))],
        }
        # The pelvis sways on one leg as when standing; the knee and ankle of the moving leg wobble.
        noise = self._sway(20 + s, q0, stance=("l" if side == "r" else "r",))
        if p.hip_knee_wobble_deg > 0 or p.hip_ankle_wobble_deg > 0:
            wobble = np.array(
                [knee, COORDINATE_INDEX[f"ankle_angle_{side}"], COORDINATE_INDEX[f"subtalar_angle_{side}"]]
            )
            std = np.array([p.hip_knee_wobble_deg, p.hip_ankle_wobble_deg, p.hip_ankle_wobble_deg]) * DEG2RAD
            noise.append((SmoothNoise.sample(rng, std, band_hz=(0.1, 1.0), channels=3), wobble, np.eye(3)))
        motion = PostureMotion(q0=q0, terms=terms, noise=noise, knee_coupling=(side, p.hip_knee_coupling))
        artefacts = self.sim.artefacts_
        t0 = float(self._rng("sta", 10 + s).uniform(0.0, float(self.session.truth.t[-1])))
        sta = {u: (_ShiftedArtefact(artefacts[u], t0) if artefacts else None) for u in UNIT_NAMES}
        truth = self._subject_recording(
            motion, p.hip_motion_s, folder, sta, stage=600 + s, kind="functional hip", side=side
        )
        sacrum_T_pelvis = np.linalg.inv(self.truth_subject.units["sacrum"].segment_T_unit)
        truth[f"hip_{side}__hip_centre_in_sacrum_unit"] = (
            sacrum_T_pelvis @ np.r_[self.truth_subject.hip_centre(side), 1.0]
        )[:3]
        return truth


# ============================================================================ helpers
def _facing_cameras() -> np.ndarray:
    """A marker facing the cameras behind the treadmill: Z along −X, Y up, X along +Z."""
    return np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]).T


def _far_away() -> np.ndarray:
    """A pose behind every camera (never detected): the wand parked between pointings."""
    return pose_matrix(_facing_cameras(), np.array([-10.0, 0.0, 0.0]))


def _feet_flat(model: LowerLimbModel, q: np.ndarray, side: str) -> np.ndarray:
    """``q`` with the ankle and subtalar angles of ``side`` that put that foot flat."""
    ia, is_ = COORDINATE_INDEX[f"ankle_angle_{side}"], COORDINATE_INDEX[f"subtalar_angle_{side}"]

    def fun(x):
        qq = q.copy()
        qq[[ia, is_]] = x
        return foot_flat_residual(model.segment_pose(qq, f"foot_{side}"), model.subject, side)

    sol = least_squares(fun, np.zeros(2), xtol=1e-14, ftol=1e-14)
    out = q.copy()
    out[[ia, is_]] = sol.x
    return out


def _nominal_template(truth: Subject) -> Subject:
    """What the lab knows before calibrating: the units' design (nominal bracelet, IMU mount
    and placement), the true marker ids and sizes, a default skeleton."""
    template = Subject(name="template")
    nominal = default_units()
    for unit, placement in template.units.items():
        placement.marker_ids = dict(truth.units[unit].marker_ids)
        placement.marker_size = truth.units[unit].marker_size
        placement.segment_T_unit = nominal[unit].segment_T_unit
    return template


def _write_wand_rows(path: Path, obs: MarkerObservations, *, names: np.ndarray, pointing: np.ndarray) -> Path:
    p, q = pose_to_position_quat(obs.poses()) if len(obs) else (np.zeros((0, 3)), np.zeros((0, 4)))
    columns = [list(map(str, names)), format_ints(pointing), format_floats(obs.t), format_ints(obs.frame)]
    columns.append(list(obs.camera))
    columns += [format_floats(p[:, k]) for k in range(3)]
    columns += [format_floats(q[:, k]) for k in range(4)]
    columns += [format_floats(obs.alt_position[:, k], nan_as_empty=True) for k in range(3)]
    columns += [format_floats(obs.alt_quaternion[:, k], nan_as_empty=True) for k in range(4)]
    return write_csv(path, WAND_COLUMNS, columns)


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items() if v is not None}
    if isinstance(x, np.generic | np.ndarray):
        return x.tolist()
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def record_calibration(
    simulator, session: Session, folder: str | Path, protocol: CalibrationProtocolConfig | None = None
) -> CalibrationRecordings:
    """Write the calibration recordings of ``simulator``'s subject into ``folder`` (see the module docstring)."""
    return CalibrationRecorder(simulator, session, copy.deepcopy(protocol) if protocol else None).record(folder)
