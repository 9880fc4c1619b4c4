"""Calibration simulated end to end (issue 16): accuracy, error budget per step, band coverage.

For each seed of ``paper2021`` (60 s), the simulator writes the trial *and* the calibration
recordings the lab would make for that subject (:mod:`gaitsam.sim.calibration_chain`).
``gaitsam calibrate`` runs on them (``imu``, ``unit``, ``wand``, ``subject``: the real
commands, in process), the trial gets the result (subject, clock offset, IMU intrinsics;
:func:`gaitsam.calibration.chain.apply_calibration`), and the estimators run on it:

- **procedures**: the paper's (one static posture, each landmark pointed once, Bell's hip
  centres, the foot frame from the tibia) and better ones, each adding one change: both
  feet flat on the floor, the functional hip centres, three pointings per landmark, three
  static postures, and (``best``) the heel and toe pointed for the feet's heading;
- **budget**: for ``paper`` and ``best``, one calibration step at a time replaced by its
  truth (landmarks, hip joint centres, the units' static poses, bracelet transforms,
  IMU-to-marker rotation, clock offset, IMU intrinsics, camera extrinsics, and all of
  them): the RMSD it costs is the chain's minus that;
- **methods**: the batch smoother on every variant; EKF-FS and the fixed-lag smoother on
  the procedures (the fixed-lag smoother's filtered σ for its coverage); the statistical
  calibration of the preset's ``[calibration]`` section beside them;
- **coverage** of the nominal 95 % band (``q ± 1.96 σ``) per DoF group.

The truth is compared on the camera clock: ``t_camera = t (1 + drift) + offset`` with the
true offset and drift, so that a wrong clock offset costs what it costs.  Everything is in
``scripts/results/bench_calibration.json`` (atomic writes after every seed).

Usage::

    nice -n 10 .venv/bin/python scripts/bench_calibration.py --seeds 1 2 3 4 5 --workers 2
    nice -n 10 .venv/bin/python scripts/bench_calibration.py --seeds 21 22 23 24 25 --light \\
        --out scripts/results/bench_calibration_heldout.json

**coverage** is measured twice: with the estimator's σ alone and with the calibration's
uncertainty added (:mod:`gaitsam.calibration.uncertainty`, the stage ``gaitsam run`` applies:
σ² = σ_est² + σ_cal², from the covariance ``calibrate subject`` writes); ``--light --coverage``
runs only what the bands need::

    nice -n 10 .venv/bin/python scripts/bench_calibration.py --seeds 1 2 3 4 5 --light --coverage \\
        --out scripts/results/bench_calibration_coverage.json
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import dataclasses
import datetime as dt
import functools
import json
import multiprocessing as mp
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import load_sim_config, provenance

RESULTS = Path(__file__).resolve().parent / "results"
PRESET = "paper2021"
SKIP_S = 1.0
POINTINGS = 3
POSTURES = 3

_PAPER = {"postures": [0], "pointings": [0], "hjc": "bell", "feet_flat": False, "foot_landmarks": False}
PROCEDURES: dict[str, dict] = {
    "paper": _PAPER,
    "feet_flat": {**_PAPER, "feet_flat": True},
    "functional_hjc": {**_PAPER, "feet_flat": True, "hjc": "functional"},
    "repeated_pointing": {**_PAPER, "feet_flat": True, "hjc": "functional", "pointings": [0, 1, 2]},
    "several_postures": {
        **_PAPER, "feet_flat": True, "hjc": "functional", "pointings": [0, 1, 2], "postures": [0, 1, 2]
    },
    "best": {
        **_PAPER,
        "feet_flat": True,
        "hjc": "functional",
        "pointings": [0, 1, 2],
        "postures": [0, 1, 2],
        "foot_landmarks": True,
    },
}  # fmt: skip
"""Each procedure adds one change to the one above it (``best``: heel and toe pointed too)."""

STEPS = (
    "landmarks",
    "hip_centre",
    "static_poses",
    "bracelet",
    "imu_rotation",
    "clock_offset",
    "imu_intrinsics",
    "camera_extrinsics",
    "all",
)
"""Calibration steps whose output the budget replaces by the truth, one at a time ("all": together)."""


# ============================================================================ metrics
def camera_clock_truth(session, clock) -> tuple[np.ndarray, np.ndarray]:
    """The truth's times on the camera clock (true offset and drift) and its q."""
    return session.truth.t * (1.0 + 1e-6 * clock.drift_ppm) + clock.imu_to_camera_offset, session.truth.q


def accuracy(t_est, q_est, t_ref, q_ref) -> dict:
    from gaitsam.gait.metrics import joint_errors

    e = joint_errors(t_est, q_est, t_ref, q_ref, skip_s=SKIP_S)
    return {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "mean_angle_cc": e["mean_angle_cc"],
        "per_dof_rmsd": {n: v["rmsd"] for n, v in e.items() if isinstance(v, dict)},
    }


def coverage(t_est, q_est, q_std, t_ref, q_ref) -> dict | None:
    from gaitsam.gait.coverage import band_coverage

    if q_std is None:
        return None
    c = band_coverage(t_est, q_est, q_std, t_ref, q_ref, skip_s=SKIP_S)
    return {"groups": c["groups"], "per_dof": c["per_dof"], "overall": c["overall"]}


def calibration_errors(subject, truth, offset: float | None, true_offset: float) -> dict:
    """How far the calibrated subject is from the true one, quantity by quantity."""
    from scipy.spatial.transform import Rotation

    out: dict = {}
    for side in ("r", "l"):
        # The hip centre where the estimator uses it: relative to the sacrum unit.
        def in_sacrum(s, side=side):
            return (np.linalg.inv(s.units["sacrum"].segment_T_unit) @ np.r_[s.hip_centre(side), 1.0])[:3]

        out[f"hip_centre_{side}_mm"] = (1000 * (in_sacrum(subject) - in_sacrum(truth))).tolist()
        out[f"femur_length_{side}_mm"] = 1000 * (subject.femur_length(side) - truth.femur_length(side))
        out[f"tibia_length_{side}_mm"] = 1000 * (subject.tibia_length(side) - truth.tibia_length(side))
    for unit, est in subject.units.items():
        tru = truth.units[unit]
        d = np.linalg.inv(tru.segment_T_unit) @ est.segment_T_unit
        R_seg = tru.segment_T_unit[:3, :3]
        out[f"{unit}_segment_rotation_deg"] = np.rad2deg(
            Rotation.from_matrix(R_seg @ d[:3, :3] @ R_seg.T).as_rotvec()
        ).tolist()  # about the segment's axes (Z: flexion)
        out[f"{unit}_segment_position_mm"] = (1000 * (est.segment_T_unit[:3, 3] - tru.segment_T_unit[:3, 3])).tolist()
        out[f"{unit}_imu_rotation_deg"] = float(
            np.rad2deg(Rotation.from_matrix(est.unit_T_imu[:3, :3].T @ tru.unit_T_imu[:3, :3]).magnitude())
        )
        for role in ("left", "right"):
            a, b = est.unit_T_marker(role), tru.unit_T_marker(role)
            out[f"{unit}_bracelet_{role}_deg"] = float(
                np.rad2deg(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude())
            )
            out[f"{unit}_bracelet_{role}_mm"] = float(1000 * np.linalg.norm(a[:3, 3] - b[:3, 3]))
    if offset is not None:
        out["clock_offset_ms"] = 1000 * (offset - true_offset)
    return out


def uncertainty_check(path: Path, subject, truth) -> dict | None:
    """How often the calibration's own standard deviations (``calibrate subject``'s Monte Carlo)
    cover its actual errors: |error| ≤ 1.96 σ, over every calibrated component."""
    import tomllib

    unc = tomllib.loads(path.read_text(encoding="utf-8")).get("calibration", {}).get("uncertainty")
    if not unc or "sacrum" not in unc:
        return None
    err = calibration_errors(subject, truth, None, 0.0)
    z = []
    for unit in subject.units:
        z += list(np.abs(err[f"{unit}_segment_rotation_deg"]) / np.asarray(unc[unit]["rotation_std_deg"]))
        z += list(np.abs(err[f"{unit}_segment_position_mm"]) / np.asarray(unc[unit]["position_std_mm"]))
    for side in ("r", "l"):
        z += list(np.abs(err[f"hip_centre_{side}_mm"]) / np.asarray(unc[f"hip_centre_{side}_std_mm"]))
        for seg in ("femur", "tibia"):
            z.append(abs(err[f"{seg}_length_{side}_mm"]) / unc[f"{seg}_length_{side}_std_mm"])
    z = np.asarray(z)
    return {"components": int(z.size), "within_1.96_sigma": float(np.mean(z <= 1.96)), "median_z": float(np.median(z))}


def calibration_nees(subject, truth) -> dict | None:
    """The calibration error's NEES ``eᵀ C⁻¹ e`` over the 28 quantities against the recorded covariance
    (expected 67 for a consistent 50-sample Monte Carlo: ``scripts/bench_calibration_consistency.py``)."""
    from gaitsam.calibration.uncertainty import calibration_covariance, calibration_parameters

    C, _ = calibration_covariance(subject)
    if C is None:
        return None
    value, dof = nees(calibration_parameters(subject, truth), C)
    return {"nees": value, "dof": dof}


def nees(e: np.ndarray, C: np.ndarray, floor: float = 1e-12) -> tuple[float, int]:
    """``eᵀ C⁺ e`` over the principal directions of ``C`` above ``floor`` (relative), and their number."""
    lam, V = np.linalg.eigh(C)
    keep = lam > floor * lam.max()
    y = V[:, keep].T @ e
    return float(np.sum(y**2 / lam[keep])), int(keep.sum())


# ============================================================================ the chain
class Chain:
    """One seed: the trial, its calibration recordings and the outputs of ``gaitsam calibrate``."""

    def __init__(self, seed: int, duration: float, work: Path, *, exact_cameras: bool = False) -> None:
        from gaitsam.sim.calibration_chain import record_calibration
        from gaitsam.sim.simulate import Simulator

        self.seed, self.work = seed, work
        cfg = copy.deepcopy(load_sim_config(PRESET))
        cfg.imu.stream = "raw"
        cfg.calibration_protocol = dataclasses.replace(
            cfg.calibration_protocol, pointings=POINTINGS, static_postures=POSTURES, foot_landmarks=True
        )
        if exact_cameras:
            cfg.markers.extrinsic_position_std = 0.0
            cfg.markers.extrinsic_rotation_std_deg = 0.0
        self.cfg = cfg
        cpu = time.process_time()
        self.sim = Simulator(cfg, seed=seed)
        self.session = self.sim.simulate(duration)
        self.recordings = record_calibration(self.sim, self.session, work / "recordings")
        self.record_cpu_s = time.process_time() - cpu
        self.truth_subject = self.session.truth.subject
        self.t_ref, self.q_ref = camera_clock_truth(self.session, cfg.clock)

    # ------------------------------------------------------------------ gaitsam calibrate
    def run_cli(self) -> dict:
        """``gaitsam calibrate imu / unit / wand`` on the recordings, as a lab would run them."""
        from gaitsam.calibration.imu_intrinsics import load_imu_intrinsics
        from gaitsam.cli import main
        from gaitsam.cli.calibrate import load_unit_calibration, load_wand_tip
        from gaitsam.conventions import UNIT_NAMES

        rec, out = self.recordings, self.work / "calibration"
        out.mkdir(exist_ok=True)
        cpu = time.process_time()
        self.intrinsics, self.units = {}, []
        for unit in UNIT_NAMES:
            imu_toml, unit_toml = out / f"imu_{unit}.toml", out / f"unit_{unit}.toml"
            _cli(main, ["calibrate", "imu", str(rec.imu[unit]), "--unit", unit, "--out", str(imu_toml)])
            _cli(
                main,
                [
                    "calibrate", "unit", "--unit", unit, "--dynamic", str(rec.wave[unit]), "--static",
                    str(rec.bracelet[unit]), "--imu", str(imu_toml), "--out", str(unit_toml),
                ],
            )  # fmt: skip
            self.intrinsics[unit] = load_imu_intrinsics(imu_toml)
            self.units.append(load_unit_calibration(unit_toml))
        _cli(main, ["calibrate", "wand", str(rec.wand_pivot), "--out", str(out / "wand.toml")])
        self.tip = load_wand_tip(out / "wand.toml")
        self.cli_cpu_s = time.process_time() - cpu
        return {"cpu_s": self.cli_cpu_s}

    def cli_subject(self, procedure: str, *, uncertainty_samples: int | None = None) -> Path:
        """``gaitsam calibrate subject`` for one procedure, on landmark files holding its pointings
        (``uncertainty_samples``: the Monte Carlo's, else the command's default)."""
        from gaitsam.cli import main

        spec = PROCEDURES[procedure]
        rec, out = self.recordings, self.work / "calibration"
        landmarks = []
        for k in spec["postures"]:
            path = out / f"{procedure}_landmarks_{k}.csv"
            _select_pointings(rec.landmarks[k], path, spec["pointings"], _names(spec))
            landmarks.append(str(path))
        argv = ["calibrate", "subject", "--landmarks", *landmarks]
        argv += ["--static", *[str(rec.static[k]) for k in spec["postures"]], "--wand", str(out / "wand.toml")]
        argv += ["--units", *[str(out / f"unit_{u.unit}.toml") for u in self.units], "--hjc", spec["hjc"]]
        if spec["hjc"] == "functional":
            argv += ["--hip-motion", str(rec.hip["r"]), str(rec.hip["l"])]
        if spec["feet_flat"]:
            argv.append("--feet-flat")
        if uncertainty_samples is not None:
            argv += ["--uncertainty-samples", str(uncertainty_samples)]
        path = out / f"subject_{procedure}.toml"
        _cli(main, [*argv, "--out", str(path)])
        return path

    # ------------------------------------------------------------------ library calls, with exact steps
    def subject(self, procedure: str, exact: tuple[str, ...] = ()):
        """The calibrated subject of ``procedure`` with the steps in ``exact`` replaced by the truth."""
        from gaitsam.calibration.chain import StaticPosture, apply_units, calibrate_subject
        from gaitsam.calibration.landmarks import Pointing, pointings_from_wand
        from gaitsam.cli.calibrate import read_wand_csv
        from gaitsam.session import Session

        spec = PROCEDURES[procedure]
        rec, arrays = self.recordings, self.recordings.truth["arrays"]
        units = self.units_exact(exact)
        template = apply_units(Session.load(rec.static[0]).subject, units)
        postures = []
        for k in spec["postures"]:
            session = Session.load(rec.static[k])
            rows = read_wand_csv(rec.landmarks[k])
            names = _names(spec)
            pointings = [
                p for p in pointings_from_wand(rows, self.tip) if p.index in spec["pointings"] and p.name in names
            ]
            if "landmarks" in exact or "all" in exact:
                # The true landmark at each pointing's instant, in the cameras' R0 as measured ones are.
                R0 = self.r0_est
                pointings = [
                    Pointing(
                        p.name,
                        p.index,
                        p.t,
                        R0[:3, :3] @ arrays[f"static_{k}__landmark__{p.name}"][p.index] + R0[:3, 3],
                        p.frames,
                        0.0,
                    )
                    for p in pointings
                ]
            poses = None
            if "static_poses" in exact or "all" in exact:
                poses = {u: _mean_pose(arrays[f"static_{k}__{u}__w_T_unit"]) for u in template.units}
                # Expressed through the cameras' estimated R0, as the measured ones are.
                poses = {u: self.r0_est @ T for u, T in poses.items()}
            postures.append(StaticPosture(session, pointings, source=f"static_{k}", unit_poses=poses))
        hip_sessions = hip_centres = None
        if spec["hjc"] == "functional" or "hip_centre" in exact or "all" in exact:
            if "hip_centre" in exact or "all" in exact:
                hip_centres = {s: arrays[f"hip_{s}__hip_centre_in_sacrum_unit"] for s in ("r", "l")}
            else:
                hip_sessions = {s: Session.load(rec.hip[s]) for s in ("r", "l")}
        hjc = "functional" if (hip_centres is not None or spec["hjc"] == "functional") else spec["hjc"]
        subject, report = calibrate_subject(
            postures,
            template,
            hjc_method=hjc,
            feet_flat=spec["feet_flat"],
            hip_sessions=hip_sessions,
            hip_centres_unit=hip_centres,
        )
        return subject, report

    @property
    def r0_est(self) -> np.ndarray:
        """The calibrated cameras' R0 against the true one: 4×4 identity when the cameras are
        exact.  The observations are expressed through each camera's calibrated pose, whose
        error is that camera's own; their mean stands for R0 as the trial sees it."""
        from scipy.spatial.transform import Rotation

        poses = []
        for cam in self.cfg.cameras:
            poses.append(np.asarray(self.session.cameras[cam.name]) @ np.linalg.inv(cam.w_T_camera()))
        T = np.eye(4)
        T[:3, :3] = Rotation.from_matrix(np.array([P[:3, :3] for P in poses])).mean().as_matrix()
        T[:3, 3] = np.mean([P[:3, 3] for P in poses], axis=0)
        return T

    def units_exact(self, exact: tuple[str, ...]):
        arrays = self.recordings.truth["arrays"]
        units = copy.deepcopy(self.units)
        for u in units:
            if "bracelet" in exact or "all" in exact:
                u.unit_T_left = arrays[f"{u.unit}__unit_T_left"].copy()
                u.unit_T_right = arrays[f"{u.unit}__unit_T_right"].copy()
            if "imu_rotation" in exact or "all" in exact:
                u.unit_T_imu = arrays[f"{u.unit}__unit_T_imu"].copy()
        return units

    def trial(self, subject, exact: tuple[str, ...] = ()):
        """The trial with a calibrated subject, the chain's (or the true) clock offset and
        IMU intrinsics."""
        from gaitsam.calibration.chain import apply_calibration, clock_offset
        from gaitsam.calibration.imu_intrinsics import ImuIntrinsics

        offset = clock_offset(self.units)[0]
        if "clock_offset" in exact or "all" in exact:
            offset = self.cfg.clock.imu_to_camera_offset
        intrinsics = self.intrinsics
        if "imu_intrinsics" in exact or "all" in exact:
            s = self.session.truth.sensors
            intrinsics = {
                u: ImuIntrinsics(
                    accelerometer=_ExactIntrinsics(s[f"{u}__acc_M"], s[f"{u}__acc_b"]),
                    gyroscope=_ExactIntrinsics(s[f"{u}__gyro_M"], s[f"{u}__gyro_b"]),
                    unit=u,
                )
                for u in self.intrinsics
            }
        return apply_calibration(self.session, subject=subject, imu_to_camera_offset=offset, intrinsics=intrinsics)

    def statistical_trial(self):
        """The trial as the other benchmarks see it: the preset's statistical calibration."""
        from gaitsam.session import ImuStream

        out = copy.copy(self.session)
        s = self.session.truth.sensors
        out.imu = {
            u: ImuStream(t=st.t, acc=s[f"{u}__acc_calibrated"], gyro=s[f"{u}__gyro_calibrated"])
            for u, st in self.session.imu.items()
        }
        return out


class _ExactIntrinsics:
    """True intrinsics ``raw = M x + b`` applied as a calibration: ``x = M⁻¹ (raw − b)``."""

    def __init__(self, M, b) -> None:
        self.M, self.b = np.asarray(M), np.asarray(b)

    def apply(self, raw):
        return np.linalg.solve(self.M, (np.asarray(raw) - self.b).T).T


def _mean_pose(T: np.ndarray) -> np.ndarray:
    from gaitsam.calibration.unit_poses import mean_pose

    return mean_pose(T)[0]


def _names(spec: dict) -> tuple[str, ...]:
    from gaitsam.calibration.anatomy import FOOT_LANDMARK_NAMES, LANDMARK_NAMES

    return LANDMARK_NAMES + (FOOT_LANDMARK_NAMES if spec["foot_landmarks"] else ())


def _select_pointings(src: Path, dst: Path, pointings: list[int], names: tuple[str, ...]) -> None:
    """A copy of a wand landmark file with only the listed pointings of the listed landmarks."""
    lines = src.read_text(encoding="utf-8").splitlines()
    header = lines[0].split(",")
    col, name = header.index("pointing"), header.index("name")
    keep = [lines[0]] + [
        line for line in lines[1:] if int(line.split(",")[col]) in pointings and line.split(",")[name] in names
    ]
    dst.write_text("\n".join(keep) + "\n", encoding="utf-8")


def _cli(main, argv: list[str]) -> None:
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(argv)
    if code != 0:
        raise RuntimeError(f"gaitsam {' '.join(argv[:2])} failed: {err.getvalue().strip()}")


# ============================================================================ estimation
RESPONSE_SAMPLES = 4
"""Re-estimates per method and seed that measure the estimator's own response to calibration errors
(:func:`gaitsam.calibration.uncertainty.estimator_response_scale`); 0 leaves it out."""


def with_calibration(subject, t, q, std, t_ref, q_ref, reestimate=None, samples: int = 0) -> dict:
    """Coverage once the calibration's uncertainty is added (:mod:`gaitsam.calibration.uncertainty`,
    the pipeline's stage): σ² = σ_est² + σ_cal² per DoF and sample, σ_cal from inverse geometry's
    response (``coverage_calibrated``) and, with ``reestimate`` and ``samples``, scaled to the
    estimator's own response (``coverage_calibrated_estimator``), from the same Σ_cal; and the
    stage's report."""
    from gaitsam.calibration.uncertainty import calibration_coordinate_covariance, estimator_response_scale

    if std is None:
        return {"calibration_stage": {"applied": False, "reason": "the estimator gives no covariance"}}
    cov, report = calibration_coordinate_covariance(subject, t, q)
    out: dict = {"calibration_stage": report}
    if cov is None:
        return out
    var = np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None)
    out["coverage_calibrated"] = coverage(t, q, np.sqrt(np.square(std) + var), t_ref, q_ref)
    if reestimate is not None and samples > 0:
        from gaitsam.calibration.uncertainty import calibration_covariance

        scale, response = estimator_response_scale(
            subject, t, q, calibration_covariance(subject)[0], reestimate, samples=samples
        )
        report["estimator_response"] = response
        out["coverage_calibrated_estimator"] = coverage(t, q, np.sqrt(np.square(std) + var * scale**2), t_ref, q_ref)
    return out


def _with_subject(session, subject):
    out = copy.copy(session)
    out.subject = subject
    return out


def _filtered(method: str, session) -> tuple[np.ndarray, np.ndarray, np.ndarray, object]:
    """The online estimator's estimates as they were emitted (t, q, σ; one per time) and its final trajectory."""
    from gaitsam.estimators.registry import make_estimator

    online = make_estimator(method, overrides={"online": {"filtered_std": True}}).online(session)
    t, q, std = [], [], []
    for item in session.measurement_stream():
        est = online.push(item)
        if est is not None and est.q_std is not None:
            t.append(est.t)
            q.append(est.q)
            std.append(est.q_std)
    traj = online.finish()
    t, q, std = np.asarray(t), np.asarray(q), np.asarray(std)
    order = np.unique(t, return_index=True)[1]
    return t[order], q[order], std[order], traj


def run_method(method: str, session, t_ref, q_ref, *, response_samples: int = RESPONSE_SAMPLES) -> dict:
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator

    with threadpool_limits(1):
        if method == "fixed-lag":
            wall, cpu = time.perf_counter(), time.process_time()
            t, q, std, traj = _filtered(method, session)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            filtered = {"accuracy": accuracy(t, q, t_ref, q_ref), "coverage": coverage(t, q, std, t_ref, q_ref)}
            filtered.update(
                with_calibration(
                    session.subject, t, q, std, t_ref, q_ref,
                    lambda s: _filtered(method, _with_subject(session, s))[:2], response_samples,
                )
            )  # fmt: skip
            return {
                "wall_s": wall,
                "cpu_s": cpu,
                "accuracy": accuracy(traj.t, traj.q, t_ref, q_ref),
                "filtered": filtered,
            }
        est = make_estimator(method)
        wall, cpu = time.perf_counter(), time.process_time()
        traj = est.estimate(session)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu

        def reestimate(subject):
            other = est.estimate(_with_subject(session, subject))
            return other.t, other.q

        bands = with_calibration(
            session.subject, traj.t, traj.q, traj.q_std(), t_ref, q_ref, reestimate, response_samples
        )
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "accuracy": accuracy(traj.t, traj.q, t_ref, q_ref),
        "coverage": coverage(traj.t, traj.q, traj.q_std(), t_ref, q_ref),
        **bands,
    }


def run_seed(task: dict) -> dict:
    """Everything for one seed, in a worker process."""
    os.environ["GAITSAM_SMOOTHER_WORKERS"] = "1"
    seed, duration, light = task["seed"], task["duration"], task["light"]
    work = Path(tempfile.mkdtemp(prefix=f"bench_calibration_{seed}_"))
    out: dict = {"seed": seed, "load_average_1min_start": os.getloadavg()[0]}
    try:
        chain = Chain(seed, duration, work)
        chain.run_cli()
        out["record_cpu_s"], out["calibrate_cli_cpu_s"] = chain.record_cpu_s, chain.cli_cpu_s
        true_offset = chain.cfg.clock.imu_to_camera_offset
        runs: list[dict] = []
        out["runs"] = runs  # filled as the runs finish: a later failure keeps the earlier ones

        def estimate(label: str, session, methods, **meta) -> None:
            for m in methods:
                r = run_method(m, session, chain.t_ref, chain.q_ref, response_samples=task.get("response_samples", 0))
                runs.append({"variant": label, "method": m, **meta, **r})
                a = r["accuracy"]
                print(
                    f"[seed {seed}] {label} {m}: {a['mean_angle_rmsd_deg']:.2f} deg {a['mean_translation_rmsd_cm']:.2f} cm",
                    flush=True,
                )

        # The preset's statistical perturbation, as the other benchmarks see the trial.
        stat = chain.statistical_trial()
        out["calibration_errors"] = {
            "statistical": calibration_errors(stat.subject, chain.truth_subject, stat.imu_to_camera_offset, true_offset)
        }
        if not task.get("coverage"):
            estimate("statistical", stat, ["batch"] if light else ["batch", "ekf-fs"], procedure="statistical")
        procedures = ["paper", "best"] if light else list(PROCEDURES)
        reports = {}
        for procedure in procedures:
            if procedure in ("paper", "best"):
                # The real command for these two; the others through the same library calls.
                from gaitsam.subject import Subject

                try:
                    path = chain.cli_subject(procedure)
                except RuntimeError as e:  # the calibration refused a recording: the seed's other procedures go on
                    out.setdefault("refused", {})[procedure] = str(e)
                    print(f"[seed {seed}] {procedure}: refused: {e}", flush=True)
                    continue
                subject = Subject.load(path)
                reports[procedure] = {
                    "uncertainty_check": uncertainty_check(path, subject, chain.truth_subject),
                    "nees": calibration_nees(subject, chain.truth_subject),
                }
            else:
                subject, reports[procedure] = chain.subject(procedure)
            session = chain.trial(subject)
            out["calibration_errors"][procedure] = calibration_errors(
                subject, chain.truth_subject, session.imu_to_camera_offset, true_offset
            )
            methods = ["batch"]
            if procedure == "best" or (procedure == "paper" and not task.get("coverage")):
                methods += ["ekf-fs"]
            if procedure == "best":
                methods += ["fixed-lag"]
            estimate(procedure, session, methods, procedure=procedure)
        if not light:
            for procedure in ("paper", "best"):
                for step in STEPS:
                    if step == "camera_extrinsics":
                        continue
                    subject, _ = chain.subject(procedure, exact=(step,))
                    session = chain.trial(subject, exact=(step,))
                    out["calibration_errors"][f"{procedure}/{step}"] = calibration_errors(
                        subject, chain.truth_subject, session.imu_to_camera_offset, true_offset
                    )
                    estimate(f"{procedure}/{step}", session, ["batch"], procedure=procedure, exact=step)
            # Camera extrinsics: the same seed simulated with exact cameras (trial and recordings).
            exact = Chain(seed, duration, work / "exact_cameras", exact_cameras=True)
            exact.run_cli()
            for procedure in ("paper", "best"):
                subject = exact.subject(procedure)[0]
                session = exact.trial(subject)
                estimate(
                    f"{procedure}/camera_extrinsics", session, ["batch"], procedure=procedure, exact="camera_extrinsics"
                )
        out["calibration_reports"] = _jsonable_report(reports)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out["load_average_1min_end"] = os.getloadavg()[0]
    return out


def guarded(run: Callable[[dict], dict], task: dict) -> dict:
    """``run(task)`` for one seed, a failure recorded (with its reason) instead of stopping the others."""
    import traceback

    try:
        return run(task)
    except Exception as e:  # a refused recording is a result too: the seed's calibration failed
        return {"seed": task["seed"], "error": repr(e), "traceback": traceback.format_exc()}


def run_and_write(tasks: list[dict], args, run_seed, write) -> list[dict]:
    """Every seed's ``run_seed`` (guarded), ``write`` after each (``"complete": false``) and once at the end."""
    seeds = run_tasks(
        tasks,
        args.workers,
        functools.partial(guarded, run_seed),
        lambda done: write(args.out, args, done, complete=False),
    )
    write(args.out, args, seeds, complete=True)
    return seeds


def calibrated_subjects(chain, procedures, out: dict, **kwargs):
    """``(procedure, subject file)`` of ``gaitsam calibrate subject`` for each procedure; a refusal is
    recorded in ``out["refused"]`` (with its reason) and the next procedure goes on."""
    for procedure in procedures:
        try:
            yield procedure, chain.cli_subject(procedure, **kwargs)
        except RuntimeError as e:
            out.setdefault("refused", {})[procedure] = str(e)
            print(f"[seed {chain.seed}] {procedure}: refused: {e}", flush=True)


def close_seed(out: dict, work: Path, cpu: float, wall: float) -> None:
    """A seed's scratch folder removed and its cost and final load recorded (``cpu``, ``wall``: at its start)."""
    shutil.rmtree(work, ignore_errors=True)
    out["cpu_s"], out["wall_s"] = time.process_time() - cpu, time.perf_counter() - wall
    out["load_average_1min_end"] = os.getloadavg()[0]


def _jsonable_report(x):
    if isinstance(x, dict):
        return {str(k): _jsonable_report(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable_report(v) for v in x]
    if isinstance(x, np.generic | np.ndarray):
        return x.tolist()
    return x


# ============================================================================ summary
def summarise(seeds: list[dict]) -> dict:
    rows = [dict(r, seed=s["seed"]) for s in seeds for r in s.get("runs", [])]
    table: dict = {}
    for r in rows:
        table.setdefault(r["variant"], {}).setdefault(r["method"], []).append(r)
    out: dict = {"variants": {}}
    for variant, by_method in table.items():
        for method, rs in by_method.items():
            entry = {
                "seeds": [r["seed"] for r in rs],
                "mean_angle_rmsd_deg": float(np.mean([r["accuracy"]["mean_angle_rmsd_deg"] for r in rs])),
                "mean_translation_rmsd_cm": float(np.mean([r["accuracy"]["mean_translation_rmsd_cm"] for r in rs])),
                "per_dof_rmsd": {
                    n: float(np.mean([r["accuracy"]["per_dof_rmsd"][n] for r in rs]))
                    for n in rs[0]["accuracy"]["per_dof_rmsd"]
                },
                "wall_s": float(np.mean([r["wall_s"] for r in rs])),
                "cpu_s": float(np.mean([r["cpu_s"] for r in rs])),
            }
            cov_key = "coverage" if rs[0].get("coverage") else None
            if method == "fixed-lag":
                entry["filtered"] = {
                    "mean_angle_rmsd_deg": float(
                        np.mean([r["filtered"]["accuracy"]["mean_angle_rmsd_deg"] for r in rs])
                    ),
                    **_coverage_summary([r["filtered"] for r in rs]),
                }
            elif cov_key:
                entry.update(_coverage_summary(rs))
            out["variants"].setdefault(variant, {})[method] = entry
    v = out["variants"]
    budget: dict = {}
    for procedure in ("paper", "best"):
        if procedure not in v or "batch" not in v[procedure]:
            continue
        base = v[procedure]["batch"]
        budget[procedure] = {"chain_deg": base["mean_angle_rmsd_deg"], "chain_cm": base["mean_translation_rmsd_cm"]}
        for step in STEPS:
            key = f"{procedure}/{step}"
            if key in v:
                e = v[key]["batch"]
                budget[procedure][step] = {
                    "cost_deg": base["mean_angle_rmsd_deg"] - e["mean_angle_rmsd_deg"],
                    "cost_cm": base["mean_translation_rmsd_cm"] - e["mean_translation_rmsd_cm"],
                    "with_step_exact_deg": e["mean_angle_rmsd_deg"],
                }
    out["budget"] = budget
    if "best" in v:
        best = v["best"]
        targets = {
            "batch_mean_angle_rmsd_le_2.3": best["batch"]["mean_angle_rmsd_deg"] <= 2.3,
            "batch_pelvis_translations_le_0.5_cm": best["batch"]["mean_translation_rmsd_cm"] <= 0.5,
        }
        if "ekf-fs" in best:
            targets["batch_over_ekf_fs"] = best["batch"]["mean_angle_rmsd_deg"] / best["ekf-fs"]["mean_angle_rmsd_deg"]
        for method in ("batch", "fixed-lag"):
            entry = best.get(method, {})
            entry = entry.get("filtered", entry)
            for key, label in (
                ("coverage_groups", "estimator_alone"),
                ("coverage_groups_calibrated", "calibrated"),
                ("coverage_groups_calibrated_estimator", "calibrated_estimator_response"),
            ):
                groups = entry.get(key)
                if groups:
                    targets[f"{method}_coverage_in_90_98_every_group_{label}"] = all(
                        0.90 <= c <= 0.98 for c in groups.values()
                    )
        out["targets"] = targets
    return out


def _coverage_summary(rs: list[dict]) -> dict:
    """Mean coverage per group without and with the calibration's uncertainty, the stage's cost
    and what σ_cal it added (median over samples, mean over seeds)."""
    out: dict = {
        "coverage_groups": _mean_groups([r["coverage"] for r in rs]),
        "coverage_groups_calibrated": _mean_groups([r.get("coverage_calibrated") for r in rs]),
        "coverage_groups_calibrated_estimator": _mean_groups([r.get("coverage_calibrated_estimator") for r in rs]),
    }
    stages = [r.get("calibration_stage") or {} for r in rs]
    applied = [s for s in stages if s.get("applied")]
    if applied:
        out["calibration_stage"] = {
            "seeds_applied": len(applied),
            "cpu_s": float(np.mean([s["cpu_s"] for s in applied])),
            "frames_propagated": float(np.mean([s["frames_propagated"] for s in applied])),
            "median_std_cal": {
                n: float(np.mean([s["median_std"][n] for s in applied])) for n in applied[0]["median_std"]
            },
            "median_std_units": applied[0]["median_std_units"],
            "source": sorted({s["source"] for s in applied}),
        }
        scales = [s["estimator_response"]["scale"] for s in applied if "estimator_response" in s]
        if scales:
            out["calibration_stage"]["estimator_response_scale"] = {
                n: float(np.sqrt(np.mean([sc[n] ** 2 for sc in scales]))) for n in scales[0]
            }
            out["calibration_stage"]["estimator_response_cpu_s"] = float(
                np.mean([s["estimator_response"]["cpu_s"] for s in applied if "estimator_response" in s])
            )
    else:
        out["calibration_stage"] = {"seeds_applied": 0, "reasons": sorted({str(s.get("reason")) for s in stages})}
    return out


def _mean_groups(covs: list[dict | None]) -> dict | None:
    covs = [c for c in covs if c]
    if not covs:
        return None
    return {g: float(np.mean([c["groups"][g] for c in covs])) for g in covs[0]["groups"]}


def header(script: str, args, complete: bool) -> dict:
    """What every calibration benchmark's JSON starts with: the run, the machine, the code."""
    return {
        "script": script,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "complete": complete,
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": mp.cpu_count()},
        "provenance": provenance(PRESET),
        "preset": PRESET,
        "duration_s": args.duration,
        "seeds": args.seeds,
    }


def run_tasks(tasks: list[dict], workers: int, guarded, on_result) -> list[dict]:
    """``guarded(task)`` for every task, in ``workers`` spawned processes (or in this one);
    ``on_result(results so far)`` after each, so that a partial run is written."""
    results: list[dict] = []
    if workers <= 1:
        for t in tasks:
            results.append(guarded(t))
            on_result(results)
        return results
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        for fut in cf.as_completed([pool.submit(guarded, t) for t in tasks]):
            results.append(fut.result())
            on_result(results)
    return results


def write(path: Path, args, seeds: list[dict], complete: bool) -> None:
    from gaitsam.io.atomic import atomic_write_text

    doc = {
        **header("scripts/bench_calibration.py", args, complete),
        "skip_s": SKIP_S,
        "light": args.light,
        "coverage_only": args.coverage,
        "response_samples": args.response_samples if args.coverage else 0,
        "procedures": PROCEDURES,
        "steps": list(STEPS),
        "calibration_protocol": dataclasses.asdict(load_sim_config(PRESET).calibration_protocol),
        "truth_clock": "camera clock: t (1 + drift) + true offset",
        "summary": summarise(seeds),
        "per_seed": sorted(seeds, key=lambda s: s["seed"]),
    }
    atomic_write_text(path, json.dumps(doc, indent=1, default=_jsonable_report) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--light", action="store_true", help="paper and best procedures only, no budget")
    ap.add_argument(
        "--coverage",
        action="store_true",
        help="with --light: the bands only (paper: batch; best: batch, EKF-FS, fixed-lag; no statistical run)",
    )
    ap.add_argument(
        "--response-samples",
        type=int,
        default=RESPONSE_SAMPLES,
        help="with --coverage: re-estimates per method measuring the estimator's own response (0: inverse geometry's only)",
    )
    ap.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        help="write --out from these result files' seeds (runs of one seed each), summarised together, complete if "
        "every seed of --seeds is among them; no run",
    )
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_calibration.json")
    args = ap.parse_args(argv)
    args.light = args.light or args.coverage
    if args.merge:
        docs = [json.loads(f.read_text(encoding="utf-8")) for f in args.merge]
        seeds = [s for d in docs for s in d["per_seed"]]
        # --seeds are the seeds asked for: complete only if each of them ran to its end.
        done = {s["seed"] for d in docs if d["complete"] for s in d["per_seed"]}
        args.duration = docs[0]["duration_s"]
        args.response_samples = docs[0].get("response_samples", 0)
        write(args.out, args, seeds, complete=set(args.seeds) <= done)
        print(json.dumps(summarise(seeds).get("targets", {}), indent=1))
        return 0
    tasks = [
        {"seed": s, "duration": args.duration, "light": args.light, "coverage": args.coverage,
         "response_samples": args.response_samples if args.coverage else 0}
        for s in args.seeds
    ]  # fmt: skip
    seeds = run_and_write(tasks, args, run_seed, write)
    print(json.dumps(summarise(seeds).get("targets", {}), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
