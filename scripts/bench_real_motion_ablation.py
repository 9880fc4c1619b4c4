"""Why the batch smoother loses to the per-frame fit on real motion: ablations side by side.

On sessions driven by real marker trials (:mod:`gaitsam.sim.from_markers`, ``paper2021``
sensors, calibration errors off so that only the sensors and the priors remain), one run
compares, per (trial, seed):

sensor ablations (the session rebuilt, same seed)
    ``ideal sensors`` (the ``ideal`` preset's IMU, markers and clock: noise-free PnP poses
    and IMU, no flips, no occlusion), ``ideal IMU`` (only the IMU noise-free), ``ideal
    cameras`` (only the markers noise-free), ``no flips / occlusions`` (corner noise kept,
    but every marker seen and no IPPE flip);
estimator ablations (on the ``nocal`` session, :func:`make_estimator` overrides)
    ``cameras only`` (IMU factors off), ``IMU weight x0.1``, ``motion prior weight x0.1``
    and ``x10``, ``no c1``, ``no knee limit``, ``no stance`` (the stance / pelvis-velocity
    factors off), and ``per-frame, measured``: every prior and the IMU off, so that each
    node is the fit of the model to its own measured (noisy PnP) unit poses;
references
    the per-frame fit to the noise-free unit poses (:func:`bench_real_motion.per_frame_fit`).

For each row: the mean joint-angle RMSD against the same-model reference, per DoF, and
the error of the sagittal joints (hip flexion, knee, ankle) over the gait cycle (mean
signed error and RMSD in ten bins of each side's cycle, from the trial's foot strikes or
from the heel unit's speed minima).  The IMU consistency check compares, per unit, the
simulated (noise-free) IMU with the finite differences of the noise-free unit poses at
the IMU rate, and with what the poses at the camera times imply.

Writes ``scripts/results/bench_real_motion_ablation.json`` atomically.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_real_motion_ablation.py --seeds 1 2 3
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import time
from pathlib import Path

import numpy as np

from bench_real_motion import RESULTS, _nocal, per_frame_fit, same_model_errors, walking_trials, write_results

DEFAULT_TRIALS = ("motionanalysis_walk1.c3d", "subject01_walk1.trc")
SAGITTAL = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")
ALL_PRIORS_OFF = {
    "imu.enabled": False,
    "mean_angle.enabled": False,
    "stance.enabled": False,
    # The graph needs a motion model for the joint velocities: one so weak (10⁶ times the shipped
    # densities) that it ties no node to its neighbours.
    "motion.angular_density": 1.6e9,
    "motion.translation_density": 2.0e5,
}
"""Every prior and the IMU off: each node is the fit of the model to its own measured unit poses
(markers with the robust kernel and the flip resolution, the knee limit kept as in the per-frame fit)."""


def estimator_ablations(base: dict) -> dict[str, dict]:
    """Overrides per estimator row; ``base`` are the shipped batch's values they scale."""
    return {
        "batch": {},
        "cameras only": {"imu.enabled": False},
        "IMU weight x0.1": {
            "imu.acc_noise_density": base["acc"] * np.sqrt(10.0),
            "imu.gyro_noise_density": base["gyro"] * np.sqrt(10.0),
        },
        "motion prior weight x0.1": {
            "motion.angular_density": base["angular"] * 10.0,
            "motion.translation_density": base["translation"] * 10.0,
        },
        "motion prior weight x10": {
            "motion.angular_density": base["angular"] / 10.0,
            "motion.translation_density": base["translation"] / 10.0,
        },
        "no c1": {"mean_angle.enabled": False},
        "no knee limit": {"knee_limit.enabled": False},
        "no stance": {"stance.enabled": False},
        "per-frame, measured": dict(ALL_PRIORS_OFF),
    }


def sensor_variants(config) -> dict:
    """The nocal config and its sensor ablations."""
    from gaitsam.sim.config import load_preset

    ideal = load_preset("ideal")
    nocal = _nocal(config)
    clean_markers = dataclasses.replace(
        nocal.markers,
        max_view_angle_deg=90.0,
        min_side_px=0.0,
        image_margin_px=0.0,
        miss_probability=0.0,
        flip_probability=0.0,
        drop_probability=0.0,
        limb_radius=0.0,
    )
    return {
        "nocal": nocal,
        "ideal sensors": dataclasses.replace(nocal, imu=ideal.imu, markers=ideal.markers, clock=ideal.clock),
        "ideal IMU": dataclasses.replace(nocal, imu=ideal.imu),
        "ideal cameras": dataclasses.replace(nocal, markers=ideal.markers, clock=ideal.clock),
        "no flips / occlusions": dataclasses.replace(nocal, markers=clean_markers),
    }


def run_method(session, overrides: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator

    with threadpool_limits(1):
        estimator = make_estimator("batch", overrides={"batch.workers": 1, **overrides})
        wall, cpu = time.perf_counter(), time.process_time()
        traj = estimator.estimate(session)
    return traj.t, traj.q, {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}


def cycle_profile(t: np.ndarray, q: np.ndarray, session, clock: float, skip: float, bins: int = 10) -> dict:
    """Signed error and RMSD (deg) of the sagittal joints in ``bins`` bins of each side's gait cycle."""
    from gaitsam.conventions import COORDINATE_INDEX

    t_ref, q_ref = session.truth.t, session.truth.q
    keep = (t_ref + clock >= t[0] + skip) & (t_ref + clock <= t[-1])
    tr = t_ref[keep]
    err = {
        name: np.rad2deg(np.interp(tr + clock, t, q[:, COORDINATE_INDEX[name]]) - q_ref[keep, COORDINATE_INDEX[name]])
        for name in SAGITTAL
    }
    out = {}
    for side in ("r", "l"):
        strikes = heel_strikes(session, side)
        phase = np.full(tr.size, np.nan)
        for a, b in itertools.pairwise(strikes):
            inside = (tr >= a) & (tr < b)
            phase[inside] = (tr[inside] - a) / (b - a)
        known = np.isfinite(phase)
        idx = np.minimum((phase[known] * bins).astype(int), bins - 1)
        for name in SAGITTAL:
            if not name.endswith(side):
                continue
            e = err[name][known]
            out[name] = {
                "mean_error_deg": [float(np.mean(e[idx == i])) if np.any(idx == i) else None for i in range(bins)],
                "rmsd_deg": [
                    float(np.sqrt(np.mean(e[idx == i] ** 2))) if np.any(idx == i) else None for i in range(bins)
                ],
            }
        out[f"strikes_{side}"] = [float(s) for s in strikes]
    return out


def heel_strikes(session, side: str) -> np.ndarray:
    """Heel strikes of one side on the truth's clock: the heel unit's speed minima after its swing peaks."""
    from scipy.signal import find_peaks

    T = np.asarray(session.truth.sensors[f"heel_{side}__w_T_unit"])
    t = np.asarray(session.imu[f"heel_{side}"].t, dtype=float)
    # The height of the heel unit: a strike is where it comes down after the swing, its lowest after a peak.
    y = T[:, 1, 3]
    dt_s = float(np.median(np.diff(t)))
    peaks, _ = find_peaks(y, distance=max(1, int(0.6 / dt_s)), prominence=0.03)
    strikes = []
    for p in peaks:
        after = np.arange(p, min(y.size, p + int(0.4 / dt_s)))
        if after.size > 1:
            strikes.append(t[after[np.argmin(y[after])]])
    return np.asarray(strikes)


def imu_consistency(session) -> dict:
    """Simulated noise-free IMU against finite differences of the noise-free unit poses.

    Angular rate: ``log(R_kᵀ R_k+1) / dt`` (body frame, midpoint); specific force:
    ``R_imuᵀ (p̈ − g)`` with ``p̈`` the second central difference of the IMU origin.  The RMS
    of the differences (and of the signals) per unit, at the IMU rate (100 Hz: the
    spline's own consistency) and from the poses at the 60 Hz camera times.
    """
    from scipy.spatial.transform import Rotation

    from gaitsam.conventions import GRAVITY, UNIT_NAMES

    out = {}
    sensors = session.truth.sensors
    for unit in UNIT_NAMES:
        t = np.asarray(session.imu[unit].t, dtype=float)
        T = np.asarray(sensors[f"{unit}__w_T_imu"])
        gyro, acc = np.asarray(sensors[f"{unit}__gyro"]), np.asarray(sensors[f"{unit}__acc"])
        dt_s = np.diff(t)
        R = Rotation.from_matrix(T[:, :3, :3])
        w_fd = (R[:-1].inv() * R[1:]).as_rotvec() / dt_s[:, None]
        w_mid = 0.5 * (gyro[:-1] + gyro[1:])
        p = T[:, :3, 3]
        a_fd = (p[2:] - 2 * p[1:-1] + p[:-2]) / (dt_s[1:, None] * dt_s[:-1, None])
        f_fd = np.einsum("nji,nj->ni", T[1:-1, :3, :3], a_fd - GRAVITY)
        out[unit] = {
            "gyro_rms_rad_s": float(np.sqrt(np.mean(gyro**2))),
            "gyro_minus_pose_fd_rms_rad_s": float(np.sqrt(np.mean((w_mid - w_fd) ** 2))),
            "acc_dynamic_rms_mps2": float(np.sqrt(np.mean((acc - acc.mean(axis=0)) ** 2))),
            "acc_minus_pose_fd_rms_mps2": float(np.sqrt(np.mean((acc[1:-1] - f_fd) ** 2))),
            "acc_max_abs_mps2": float(np.max(np.linalg.norm(acc, axis=1))),
            "gyro_max_abs_rad_s": float(np.max(np.linalg.norm(gyro, axis=1))),
        }
    return out


def spline_consistency(simulator) -> dict:
    """The unit trajectories' spline against the trial's own samples (what the IMU is differentiated from).

    At the trial's frames: the spline's angular rate and acceleration against the finite
    differences of the sampled unit poses (``log(R_kᵀ R_k+1) / dt``, second central
    difference of the origin), RMS per unit.  Large values would mean that the spline adds
    motion between the samples that the poses do not imply.
    """
    from scipy.spatial.transform import Rotation

    t = np.asarray(simulator.trial_.t, dtype=float)
    out = {"trial_rate_hz": float(1.0 / np.median(np.diff(t)))}
    for unit, trajectory in simulator.trajectories_.items():
        T, _, a, w, _ = trajectory.kinematics(t)
        dt_s = np.diff(t)
        R = Rotation.from_matrix(T[:, :3, :3])
        w_fd = (R[:-1].inv() * R[1:]).as_rotvec() / dt_s[:, None]
        p = T[:, :3, 3]
        a_fd = (
            2
            * ((p[2:] - p[1:-1]) / dt_s[1:, None] - (p[1:-1] - p[:-2]) / dt_s[:-1, None])
            / (dt_s[1:, None] + dt_s[:-1, None])
        )
        out[unit] = {
            "gyro_minus_fd_rms_rad_s": float(np.sqrt(np.mean((0.5 * (w[:-1] + w[1:]) - w_fd) ** 2))),
            "gyro_rms_rad_s": float(np.sqrt(np.mean(w**2))),
            "acc_minus_fd_rms_mps2": float(np.sqrt(np.mean((a[1:-1] - a_fd) ** 2))),
            "acc_rms_mps2": float(np.sqrt(np.mean(a**2))),
        }
    return out


def mean_posture_offset(session) -> dict:
    """The truth's mean leg angles minus θ_M (deg), and in units of the c1 prior's σ per DoF."""
    from gaitsam.conventions import C1_VARIANCES_18, COORDINATE_NAMES, THETA_M
    from gaitsam.estimators.config import SmootherConfig

    sigma = SmootherConfig().mean_angle.sigma_deg
    offset = np.rad2deg(np.mean(session.truth.q, axis=0) - THETA_M)
    legs = np.arange(6, 18)
    return {
        "offset_deg": {COORDINATE_NAMES[j]: float(offset[j]) for j in legs},
        "rms_offset_in_c1_sigmas": float(
            np.sqrt(np.mean((offset[legs] / (sigma * np.sqrt(C1_VARIANCES_18[legs]))) ** 2))
        ),
        "hip_flexion_offset_deg": float(np.mean([offset[COORDINATE_NAMES.index(f"hip_flexion_{s}")] for s in "rl"])),
    }


def row(label: str, t, q, session, clock: float, skip: float, extra: dict | None = None) -> dict:
    return {
        "method": label,
        **(extra or {}),
        "same_model": same_model_errors(t, q, session, clock, skip),
        "cycle": cycle_profile(t, q, session, clock, skip),
    }


def estimator_rows(session, skip: float, only: list[str] | None, tag: str) -> list[dict]:
    """Every estimator ablation and the per-frame fit to the noise-free poses on one session."""
    from gaitsam.estimators.config import SmootherConfig

    shipped = SmootherConfig()
    base = {
        "acc": shipped.imu.acc_noise_density,
        "gyro": shipped.imu.gyro_noise_density,
        "angular": shipped.motion.angular_density,
        "translation": shipped.motion.translation_density,
    }
    clock = session.imu_to_camera_offset or 0.0
    rows = []
    for label, overrides in estimator_ablations(base).items():
        if only and label not in only:
            continue
        try:
            t, q, timing = run_method(session, overrides)
        except Exception as e:  # an ablation that cannot be solved is a result
            rows.append({"method": label, "error": f"{type(e).__name__}: {e}"})
            continue
        rows.append(row(label, t, q, session, clock, skip, {"overrides": overrides, **timing}))
        print(f"  {tag} {label}: {rows[-1]['same_model']['mean_angle_rmsd_deg']:.2f}", flush=True)
    t, Q, timing = per_frame_fit(session, session.subject)
    rows.append(row("per-frame fit, noise-free poses", t, Q, session, 0.0, skip, timing))
    print(f"  {tag} per-frame fit: {rows[-1]['same_model']['mean_angle_rmsd_deg']:.2f}", flush=True)
    return rows


def run_trial(trial: dict, seed: int, preset: str, skip: float, only: list[str] | None) -> dict:
    """One real trial and seed: the estimator ablations on the nocal session, then the sensor ablations."""
    from gaitsam.sim.config import load_preset
    from gaitsam.sim.from_markers import MarkerDrivenSimulator

    name = Path(trial["trial"]).name
    out: dict = {"trial": name, "seed": seed, "rows": []}
    for variant, cfg in sensor_variants(load_preset(preset)).items():
        if only and variant != "nocal" and f"batch, {variant}" not in only:
            continue
        simulator = MarkerDrivenSimulator(cfg, seed=seed)
        session = simulator.simulate(trial["trial"], static=trial["static"])
        if variant == "nocal":
            out["imu_consistency"] = imu_consistency(session)
            out["spline_consistency"] = spline_consistency(simulator)
            out["mean_posture"] = mean_posture_offset(session)
            out["rows"] += estimator_rows(session, skip, only, f"{name} {seed}")
        else:
            t, q, timing = run_method(session, {})
            clock = session.imu_to_camera_offset or 0.0
            out["rows"].append(row(f"batch, {variant}", t, q, session, clock, skip, timing))
            print(f"  {name} {seed} batch, {variant}: {out['rows'][-1]['same_model']['mean_angle_rmsd_deg']:.2f}")
    return out


def run_simulated(seed: int, preset: str, duration: float, skip: float, only: list[str] | None) -> dict:
    """The same estimator ablations on a model-driven session without calibration errors (the control)."""
    from gaitsam.sim import simulate_session
    from gaitsam.sim.config import load_preset

    session = simulate_session(_nocal(load_preset(preset)), duration=duration, seed=seed)
    name = f"simulated {duration:g} s"
    return {
        "trial": name,
        "seed": seed,
        "imu_consistency": imu_consistency(session),
        "mean_posture": mean_posture_offset(session),
        "rows": estimator_rows(session, skip, only, f"{name} {seed}"),
    }


def summarise(runs: list[dict]) -> dict:
    table: dict = {}
    for r in runs:
        for rw in r["rows"]:
            if "same_model" not in rw:
                continue
            cell = table.setdefault(r["trial"], {}).setdefault(rw["method"], {"mean": [], "per_dof": {}})
            cell["mean"].append(rw["same_model"]["mean_angle_rmsd_deg"])
            for k, v in rw["same_model"]["per_dof_rmsd"].items():
                cell["per_dof"].setdefault(k, []).append(v)
    return {
        trial: {
            label: {
                "mean_angle_rmsd_deg": float(np.mean(c["mean"])),
                "seeds": len(c["mean"]),
                "per_dof_rmsd": {k: float(np.mean(v)) for k, v in c["per_dof"].items()},
            }
            for label, c in rows.items()
        }
        for trial, rows in table.items()
    }


def report(summary: dict) -> str:
    lines = []
    for trial, rows in summary.items():
        lines.append(f"== {trial}: mean joint-angle RMSD (deg), sagittal per DoF")
        for label, c in rows.items():
            sag = " ".join(f"{c['per_dof_rmsd'][k]:5.2f}" for k in SAGITTAL)
            lines.append(f"{label[:34].ljust(35)} {c['mean_angle_rmsd_deg']:5.2f}   {sag}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--preset", default="paper2021")
    parser.add_argument("--skip", type=float, default=0.5)
    parser.add_argument("--trials", nargs="*", default=list(DEFAULT_TRIALS))
    parser.add_argument("--only", nargs="*", help="only these rows (labels)")
    parser.add_argument("--sim-duration", type=float, default=10.0, help="the simulated control's length; 0: none")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_real_motion_ablation.json")
    args = parser.parse_args()

    trials = [t for t in walking_trials() if Path(t["trial"]).name in args.trials]
    if not trials:
        raise SystemExit(f"none of {args.trials} found among the shared walking trials")
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    runs = []
    for seed in args.seeds:
        for trial in trials:
            runs.append(run_trial(trial, seed, args.preset, args.skip, args.only))
        if args.sim_duration > 0:
            runs.append(run_simulated(seed, args.preset, args.sim_duration, args.skip, args.only))
    summary = summarise(runs)
    write_results(
        args,
        "ablations of the batch smoother on real-motion sessions without calibration errors",
        summary,
        runs,
        (start_wall, start_cpu),
        sim_duration_s=args.sim_duration,
    )
    print(report(summary))


if __name__ == "__main__":
    main()
