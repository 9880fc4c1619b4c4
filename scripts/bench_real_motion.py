"""Real motion in the benchmark: sessions driven by real marker trials, judged against a same-model reference.

For every walking marker trial in ``../shared/data`` (``c3d/*.c3d``, ``opensim/subject01_walk1.trc``
with its static trial) and every seed, one session is built by :mod:`gaitsam.sim.from_markers`
with the ``paper2021`` preset: the units ride on the trial's own skin markers, the IMU and
camera streams come from the preset, and the truth is multibody kinematics of the 18-DoF model
on all the trial's markers.  On that session, side by side:

- ``batch``, ``fixed-lag`` (online; its trajectory and its immediate, filtered estimate),
  ``ekf-fs`` and ``ekf-ca`` (the paper's V_opt, and the re-tuned
  ``scripts/results/ekf_ca_tuned.toml``), each with its shipped config;
- ``batch-no-c1``, ``fixed-lag-no-c1``: the smoothers without the c1 mean-angle prior (the
  one variant of the shipped estimators: it shows what the prior costs on real subjects);
- the per-frame fit of the model to the noise-free unit poses (``per-frame fit``: each
  frame's 18 pose residuals met by Levenberg-Marquardt, no prior, warm-started), with the
  calibrated subject the estimators get, and with the true one (``per-frame fit, true
  subject``: the floor that real soft-tissue motion and the model leave).

Every session is also built without the preset's calibration errors (the ``nocal`` rows), to
separate them from the rest.  A simulated control (``--control-duration``, default 3 s) runs the
same methods on model-driven ``paper2021`` sessions of the real trials' length, seeds alike.

Metrics: the mean RMSD over the 15 joint angles (deg) and over the pelvis translations (cm)
against the same-model reference, per DoF, first ``--skip`` s dropped; and against the file's
Plug-in-Gait angles where it has them (13 angles: pelvis tilt, obliquity and rotation, hip
flexion, adduction and rotation, knee flexion and ankle dorsiflexion per side), raw and with each
angle's mean offset removed.  Timing: wall and CPU seconds per method, the load average.

Writes ``scripts/results/bench_real_motion.json`` atomically (``--out`` to change).

Usage::

    nice -n 10 .venv/bin/python scripts/bench_real_motion.py --seeds 1 2 3 4 5
    nice -n 10 .venv/bin/python scripts/bench_real_motion.py --seeds 21 22 23 24 25 26 27 28 29 30 \\
        --out scripts/results/bench_real_motion_heldout.json
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import datetime as dt
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GAITSAM_SHARED_DATA", REPO.parent / "shared" / "data"))
EKF_CA_RETUNED = RESULTS / "ekf_ca_tuned.toml"
PIG_COMPONENTS = {
    "pelvis_tilt": ("PelvisAngles", 0),
    "pelvis_obliquity": ("PelvisAngles", 1),
    "pelvis_rotation": ("PelvisAngles", 2),
    "hip_flexion": ("HipAngles", 0),
    "hip_adduction": ("HipAngles", 1),
    "hip_rotation": ("HipAngles", 2),
    "knee_flexion": ("KneeAngles", 0),
    "ankle_dorsiflexion": ("AnkleAngles", 0),
}
"""The stored Plug-in-Gait angle (and its column) for each clinical variable."""
METHODS = ("batch", "batch-no-c1", "fixed-lag", "fixed-lag-no-c1", "ekf-fs", "ekf-ca", "ekf-ca-retuned")
SUBJECT_MEAN_METHODS = ("batch-subject-mean", "fixed-lag-subject-mean")
"""Opt-in rows (``--methods``): the smoothers with c1 towards the subject's own mean posture."""
NOCAL_METHODS = ("batch", "batch-no-c1", "fixed-lag", "fixed-lag-no-c1", "ekf-fs", *SUBJECT_MEAN_METHODS)
SUBJECT_MEAN = {
    "mean_angle.subject_mean": True,
    "mean_angle.subject_sigma_deg": 10.0,
    "mean_angle.subject_chain_sigma_deg": 0.5,
}
"""The ``*-subject-mean`` rows' overrides: μ free (σ_μ 10°) but along the stance chain (0.5°),
the best of the hierarchical candidates on seed 1 (``bench_real_motion_sweep_subject_mean_seed1.json``)."""
"""Without calibration errors the EKF-CA adds nothing to the picture: it is left out there."""
FIT_ROWS = ("per-frame fit", "per-frame fit, true subject")
KNEE_LIMIT_SIGMA = np.deg2rad(1.0)


def walking_trials() -> list[dict]:
    """Every walking C3D/TRC of the shared data, with its static trial when there is one."""
    trials = [{"trial": str(p), "static": None} for p in sorted((SHARED / "c3d").glob("*.c3d"))]
    walk = SHARED / "opensim" / "subject01_walk1.trc"
    if walk.is_file():
        static = SHARED / "opensim" / "subject01_static.trc"
        trials.append({"trial": str(walk), "static": str(static) if static.is_file() else None})
    return trials


# ----------------------------------------------------------------------------------------- metrics
def same_model_errors(t: np.ndarray, q: np.ndarray, session, clock: float, skip: float) -> dict:
    from gaitsam.gait.metrics import joint_errors

    e = joint_errors(t, q, session.truth.t + clock, session.truth.q, skip_s=skip)
    return {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "mean_angle_cc": e["mean_angle_cc"],
        "per_dof_rmsd": {name: v["rmsd"] for name, v in e.items() if isinstance(v, dict)},
    }


def pig_errors(t: np.ndarray, q: np.ndarray, session, clock: float, skip: float) -> dict | None:
    """RMSD (deg) of the clinical angles of ``q`` against the file's Plug-in-Gait angles."""
    from gaitsam.gait.variables import gait_variables_from_coordinates

    sensors = session.truth.sensors
    t_ref = session.truth.t
    keep = (t_ref + clock >= max(t[0], t_ref[0] + clock) + skip) & (t_ref + clock <= t[-1])
    if not any(k.startswith("pig__") for k in sensors) or keep.sum() < 2:
        return None
    qi = np.column_stack([np.interp(t_ref[keep] + clock, t, q[:, j]) for j in range(q.shape[1])])
    raw, shape = {}, {}
    for side, prefix in (("r", "R"), ("l", "L")):
        variables = gait_variables_from_coordinates(qi, side, np.zeros(qi.shape[0]))
        for name, (angle, column) in PIG_COMPONENTS.items():
            key = f"pig__{prefix}{angle}"
            if key not in sensors or (name.startswith("pelvis") and side == "l"):
                continue  # the pelvis once (the right side's report)
            d = variables[name] - np.asarray(sensors[key])[keep, column]
            raw[f"{name}_{side}"] = float(np.sqrt(np.mean(d**2)))
            shape[f"{name}_{side}"] = float(np.std(d))
    if not raw:
        return None
    return {
        "angles": len(raw),
        "mean_rmsd_deg": float(np.mean(list(raw.values()))),
        "mean_rmsd_offset_removed_deg": float(np.mean(list(shape.values()))),
        "per_angle_rmsd_deg": raw,
    }


def per_frame_fit(session, subject) -> tuple[np.ndarray, np.ndarray, dict]:
    """q per IMU sample from the noise-free unit poses: 18 residuals, 18 unknowns, warm-started LM.

    The first sample is solved by :meth:`LowerLimbModel.inverse_geometry` (its θ_M pull picks
    the flexed-knee branch); every later one starts at the previous solution with no prior,
    so that where the poses can be met they are met exactly.  Near full extension the two
    knee branches meet, and the batch smoother's guard is kept: a soft limit on knee
    hyperextension beyond 0° (σ 1°), without which the fit flips to the hyperextended branch.
    """
    import pinocchio as pin
    from scipy.optimize import least_squares

    from gaitsam.conventions import COORDINATE_INDEX, UNIT_NAMES
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(subject)
    sensors = session.truth.sensors
    t = np.asarray(session.imu[UNIT_NAMES[0]].t, dtype=float)
    poses = {u: np.asarray(sensors[f"{u}__w_T_unit"]) for u in UNIT_NAMES}
    weights = np.concatenate([np.full(3, 1.0 / 0.01), np.full(3, 1.0 / np.deg2rad(5.0))])
    knees = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])

    def solve(q0: np.ndarray, k: int) -> np.ndarray:
        Z_inv = [pin.SE3(poses[u][k]).inverse() for u in UNIT_NAMES]
        frames = [model.frame_id(u) for u in UNIT_NAMES]

        def fun(q):
            r, J = [], []
            pin.computeJointJacobians(model.model, model.data, model.to_pin(q))
            pin.updateFramePlacements(model.model, model.data)
            for fid, zi in zip(frames, Z_inv):
                err = zi * model.data.oMf[fid]
                r.append(weights * pin.log6(err).vector)
                Jf = pin.getFrameJacobian(model.model, model.data, fid, pin.ReferenceFrame.LOCAL)
                J.append(weights[:, None] * model.jacobian_to_gaitsam(pin.Jlog6(err) @ Jf))
            over = np.maximum(q[knees], 0.0) / KNEE_LIMIT_SIGMA
            limit = np.zeros((2, 18))
            limit[np.arange(2), knees] = (over > 0) / KNEE_LIMIT_SIGMA
            return np.concatenate([*r, over]), np.vstack([*J, limit])

        return least_squares(lambda q: fun(q)[0], q0, jac=lambda q: fun(q)[1], method="lm", xtol=1e-10).x

    Q = np.empty((t.size, 18))
    q = model.inverse_geometry({u: poses[u][0] for u in UNIT_NAMES})
    start = time.process_time()
    for k in range(t.size):
        q = solve(q, k)
        Q[k] = q
    return t, Q, {"cpu_s": time.process_time() - start}


# ----------------------------------------------------------------------------------------- running
def run_estimator(method: str, session) -> tuple[np.ndarray, np.ndarray, dict, object]:
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator

    config, overrides, name = None, None, method
    if method == "ekf-ca-retuned":
        name, config = "ekf-ca", EKF_CA_RETUNED
    elif method.endswith("-no-c1"):
        name, overrides = method.removesuffix("-no-c1"), {"mean_angle.enabled": False}
    elif method.endswith("-subject-mean"):
        name, overrides = method.removesuffix("-subject-mean"), SUBJECT_MEAN
    with threadpool_limits(1):
        estimator = make_estimator(name, config=config, overrides=overrides)
        wall, cpu = time.perf_counter(), time.process_time()
        traj = estimator.estimate(session)
        timing = {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}
    timing["load_average_1min"] = os.getloadavg()[0]
    return traj.t, traj.q, timing, traj


def evaluate(session, methods: tuple[str, ...], skip: float, fits: bool = True) -> list[dict]:
    """Every method (and the per-frame fits) on one session."""
    rows = []
    clock = session.imu_to_camera_offset or 0.0
    for method in methods:
        row: dict = {"method": method}
        try:
            t, q, timing, traj = run_estimator(method, session)
        except Exception as e:  # a method that fails on a trial is a result, not a crash
            rows.append({"method": method, "error": f"{type(e).__name__}: {e}"})
            continue
        row.update(timing)
        for key in ("start", "start_note", "start_fallback", "start_chosen"):  # where a batch started
            if key in traj.diagnostics:
                row[key] = traj.diagnostics[key]
        row["same_model"] = same_model_errors(t, q, session, clock, skip)
        row["pig"] = pig_errors(t, q, session, clock, skip)
        if method == "fixed-lag" and "q_filtered" in traj.diagnostics:
            row["filtered_same_model"] = same_model_errors(t, traj.diagnostics["q_filtered"], session, clock, skip)
        rows.append(row)
    if fits:
        subjects = [session.subject]
        calibrated, true = session.subject.to_dict(), session.truth.subject.to_dict()
        if {**calibrated, "name": ""} != {**true, "name": ""}:
            subjects.append(session.truth.subject)  # with calibration errors: the floor without them too
        for label, subject in zip(FIT_ROWS, subjects):
            t, Q, timing = per_frame_fit(session, subject)
            rows.append(
                {
                    "method": label,
                    **timing,
                    "same_model": same_model_errors(t, Q, session, 0.0, skip),
                    "pig": pig_errors(t, Q, session, 0.0, skip),
                }
            )
    return rows


def _nocal(config):
    from gaitsam.sim.anthropometry import CalibrationErrorConfig

    return dataclasses.replace(config, calibration=CalibrationErrorConfig(), name=f"{config.name}-nocal")


def run_trial(trial: dict, seed: int, preset: str, skip: float, methods: tuple[str, ...]) -> dict:
    """One (trial, seed): the session with and without calibration errors, every method on each."""
    from gaitsam.sim.config import load_preset
    from gaitsam.sim.from_markers import MarkerDrivenSimulator

    out: dict = {"trial": Path(trial["trial"]).name, "seed": seed, "static": trial["static"]}
    config = load_preset(preset)
    nocal_methods = tuple(m for m in methods if m in NOCAL_METHODS)
    for variant, cfg, names in (("paper2021", config, methods), ("nocal", _nocal(config), nocal_methods)):
        start = time.process_time()
        simulator = MarkerDrivenSimulator(cfg, seed=seed)
        session = simulator.simulate(trial["trial"], static=trial["static"])
        build_cpu = time.process_time() - start
        if variant == "paper2021":
            out["session"] = {
                "duration_s": session.metadata["duration"],
                "marker_set": session.metadata["marker_set"],
                "overground": session.metadata["overground"],
                "belt_speed": session.belt_speed,
                "units_from": session.metadata["units_from"],
                "reference": simulator.reference_.summary(),
                "scaling": simulator.marker_model_.report,
                "marker_rows": len(session.markers),
                "build_cpu_s": build_cpu,
                "trial_notes": session.metadata["trial_notes"],
            }
            out["reference_vs_pig"] = pig_errors(session.truth.t, session.truth.q, session, 0.0, skip)
        out[variant] = evaluate(session, names, skip)
    return out


def run_control(seed: int, preset: str, duration: float, skip: float, methods: tuple[str, ...]) -> dict:
    """A model-driven session of the real trials' length: what the same methods give on simulated motion."""
    from gaitsam.sim import simulate_session

    session = simulate_session(preset, duration=duration, seed=seed)
    return {"seed": seed, "duration_s": duration, "rows": evaluate(session, methods, skip)}


# ----------------------------------------------------------------------------------------- summary
def _mean(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else None


def summarise(runs: list[dict], controls: list[dict]) -> dict:
    """Means over seeds per trial and method, over all trials, and the targets."""
    labels = [*METHODS, *SUBJECT_MEAN_METHODS, *FIT_ROWS]
    summary: dict = {"per_trial": {}, "all_trials": {}, "control": {}}
    for variant in ("paper2021", "nocal"):
        table: dict = {}
        for trial in sorted({r["trial"] for r in runs}):
            rows = [row for r in runs if r["trial"] == trial for row in r[variant]]
            table[trial] = {
                label: {
                    "same_model_deg": _mean(
                        [
                            row["same_model"]["mean_angle_rmsd_deg"]
                            for row in rows
                            if row["method"] == label and "same_model" in row
                        ]
                    ),
                    "translation_cm": _mean(
                        [
                            row["same_model"]["mean_translation_rmsd_cm"]
                            for row in rows
                            if row["method"] == label and "same_model" in row
                        ]
                    ),
                    "pig_deg": _mean(
                        [row["pig"]["mean_rmsd_deg"] for row in rows if row["method"] == label and row.get("pig")]
                    ),
                    "pig_offset_removed_deg": _mean(
                        [
                            row["pig"]["mean_rmsd_offset_removed_deg"]
                            for row in rows
                            if row["method"] == label and row.get("pig")
                        ]
                    ),
                    "errors": sum(1 for row in rows if row["method"] == label and "error" in row),
                }
                for label in labels
            }
        summary["per_trial"][variant] = table
        summary["all_trials"][variant] = {
            label: {
                key: _mean([table[trial][label][key] for trial in table])
                for key in ("same_model_deg", "translation_cm", "pig_deg", "pig_offset_removed_deg")
            }
            for label in labels
        }
    if controls:
        summary["control"] = {
            label: _mean(
                [
                    row["same_model"]["mean_angle_rmsd_deg"]
                    for c in controls
                    for row in c["rows"]
                    if row["method"] == label and "same_model" in row
                ]
            )
            for label in labels
        }
    summary["targets"] = target_checks(summary["per_trial"], "batch", "fixed-lag")
    summary["targets_subject_mean"] = target_checks(summary["per_trial"], *SUBJECT_MEAN_METHODS)
    return summary


def target_checks(per_trial: dict, batch: str, fixed_lag: str) -> dict:
    """The issue's targets per variant and trial for one batch row and its fixed-lag row."""
    targets = {}
    for variant, table in per_trial.items():
        checks = {}
        for trial, t in table.items():
            b, fs, fl = t[batch]["same_model_deg"], t["ekf-fs"]["same_model_deg"], t[fixed_lag]["same_model_deg"]
            fit = t["per-frame fit"]["same_model_deg"]
            if None in (b, fs, fl, fit):
                continue
            checks[trial] = {
                "batch_deg": b,
                "batch_over_ekf_fs": b / fs,
                "batch_le_0.7_ekf_fs": b <= 0.7 * fs,
                "batch_le_3_deg": b <= 3.0,
                "batch_le_per_frame_fit": b <= fit,
                "fixed_lag_minus_batch_deg": fl - b,
                "fixed_lag_within_0.2_deg": abs(fl - b) <= 0.2,
            }
        targets[variant] = checks
    return targets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--preset", default="paper2021")
    parser.add_argument("--skip", type=float, default=0.5, help="seconds dropped at the start before comparing")
    parser.add_argument("--trials", nargs="*", help="only these trial file names")
    parser.add_argument("--methods", nargs="*", default=list(METHODS), choices=[*METHODS, *SUBJECT_MEAN_METHODS])
    parser.add_argument("--control-duration", type=float, default=3.0, help="0 to skip the simulated control")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_real_motion.json")
    parser.add_argument(
        "--markdown", type=Path, nargs="+", metavar="JSON", help="print the README tables of these results and exit"
    )
    args = parser.parse_args()
    if args.markdown:
        print(markdown([json.loads(Path(p).read_text(encoding="utf-8")) for p in args.markdown]))
        return

    from bench_common import provenance
    from gaitsam.io.atomic import atomic_write_text

    trials = walking_trials()
    if args.trials:
        trials = [t for t in trials if Path(t["trial"]).name in args.trials]
    if not trials:
        raise SystemExit(f"no walking trials found under {SHARED}")
    methods = tuple(args.methods)
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    runs, controls = [], []
    with cf.ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = {
            pool.submit(run_trial, t, s, args.preset, args.skip, methods): (t, s) for t in trials for s in args.seeds
        }
        if args.control_duration > 0:
            futures.update(
                {
                    pool.submit(run_control, s, args.preset, args.control_duration, args.skip, methods): ("control", s)
                    for s in args.seeds
                }
            )
        for future in cf.as_completed(futures):
            what, seed = futures[future]
            result = future.result()
            if what == "control":
                controls.append(result)
                print(f"control seed {seed}: done")
            else:
                runs.append(result)
                first = result["paper2021"][0]  # the progress line names the first method run
                rmsd = first.get("same_model", {}).get("mean_angle_rmsd_deg")
                print(f"{result['trial']} seed {seed}: {first['method']} {rmsd}")
    runs.sort(key=lambda r: (r["trial"], r["seed"]))
    controls.sort(key=lambda r: r["seed"])
    doc = {
        "what": "real marker trials driving paper2021 sessions, every method against the same-model reference",
        "preset": args.preset,
        "seeds": args.seeds,
        "skip_s": args.skip,
        "methods": list(methods),
        "trials": [
            {"trial": Path(t["trial"]).name, "static": Path(t["static"]).name if t["static"] else None} for t in trials
        ],
        "provenance": provenance(args.preset),
        "machine": {
            "node": platform.node(),
            "cpus": os.cpu_count(),
            "load_average_end": os.getloadavg(),
            "workers": args.workers,
        },
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "total_wall_s": time.perf_counter() - start_wall,
        "total_cpu_s_main": time.process_time() - start_cpu,
        "summary": summarise(runs, controls),
        "runs": runs,
        "controls": controls,
    }
    atomic_write_text(args.out, json.dumps(doc, indent=1, default=_json_default) + "\n")
    print(f"wrote {args.out}")
    print(report(doc["summary"]))


def write_results(args, what: str, summary: dict, runs: list, start: tuple[float, float], **fields) -> dict:
    """A run's JSON, written atomically to ``args.out``: what it is, its seeds and ``fields``, the
    provenance, machine, date and CPU/wall totals (``start``: wall and CPU clocks at the start),
    then ``summary`` and ``runs``."""
    from bench_common import provenance
    from gaitsam.io.atomic import atomic_write_text

    start_wall, start_cpu = start
    doc = {
        "what": what,
        "preset": args.preset,
        "seeds": args.seeds,
        "skip_s": args.skip,
        **fields,
        "provenance": provenance(args.preset),
        "machine": {"node": platform.node(), "cpus": os.cpu_count(), "load_average_end": os.getloadavg()},
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "total_wall_s": time.perf_counter() - start_wall,
        "total_cpu_s": time.process_time() - start_cpu,
        "summary": summary,
        "runs": runs,
    }
    atomic_write_text(args.out, json.dumps(doc, indent=1, default=_json_default) + "\n")
    print(f"wrote {args.out}")
    return doc


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(type(obj))


ROW_LABELS = {
    "batch": "batch smoother",
    "batch-no-c1": "batch, no c1 mean-angle prior",
    "fixed-lag": "fixed-lag smoother (online, 1 s lag)",
    "fixed-lag-no-c1": "fixed-lag, no c1",
    "batch-subject-mean": "batch, c1 towards the subject's own mean posture",
    "fixed-lag-subject-mean": "fixed-lag, c1 towards the subject's own mean posture",
    "ekf-fs": "EKF-FS (paper tuning)",
    "ekf-ca": "EKF-CA (paper's V_opt)",
    "ekf-ca-retuned": "EKF-CA (re-tuned, Eq. 9)",
    "per-frame fit": "per-frame fit to the noise-free unit poses (calibrated subject)",
    "per-frame fit, true subject": "per-frame fit, true subject (no calibration error)",
}
SHORT = {
    "c3dorg_gait_pig.c3d": "PiG 50 Hz",
    "motionanalysis_walk1.c3d": "MA 60 Hz",
    "pycgm2_cgm24_walking01.c3d": "CGM2.4 100 Hz",
    "qualisys_walking_hybrid_2.c3d": "Qualisys 240 Hz",
    "subject01_walk1.trc": "OpenSim TRC 60 Hz",
}


def markdown(docs: list[dict]) -> str:
    """The README's real-motion table: one column per trial, seeds pooled over ``docs``, then the mean."""
    runs = [r for d in docs for r in d["runs"]]
    seeds = sorted({r["seed"] for r in runs})
    summary = summarise(runs, [c for d in docs for c in d["controls"]])
    lines = []
    for variant, title in (
        ("paper2021", "paper2021 sensors and calibration errors"),
        ("nocal", "calibration errors off"),
    ):
        table = summary["per_trial"][variant]
        trials = list(table)
        overall = summary["all_trials"][variant]
        lines.append(f"{title}, seeds {', '.join(map(str, seeds))}, same-model mean joint-angle RMSD:\n")
        lines.append("| method | " + " | ".join(SHORT.get(t, t) for t in trials) + " | mean | PiG angles |")
        lines.append("|---" * (len(trials) + 3) + "|")
        for label in [*METHODS, *SUBJECT_MEAN_METHODS, *FIT_ROWS]:
            if overall[label]["same_model_deg"] is None:
                continue
            cells = [
                f"{table[t][label]['same_model_deg']:.2f}°" if table[t][label]["same_model_deg"] is not None else "–"
                for t in trials
            ]
            pig = overall[label]["pig_deg"]
            pig_cell = f"{pig:.1f}° ({overall[label]['pig_offset_removed_deg']:.1f}°)" if pig is not None else "–"
            lines.append(
                f"| {ROW_LABELS[label]} | "
                + " | ".join(cells)
                + f" | {overall[label]['same_model_deg']:.2f}° | {pig_cell} |"
            )
        lines.append("")
    return "\n".join(lines)


def report(summary: dict) -> str:
    lines = []
    for variant in ("paper2021", "nocal"):
        lines.append(f"== {variant}: mean joint-angle RMSD (deg) against the same-model reference, mean over seeds")
        table = summary["per_trial"][variant]
        labels = [
            label for label in (*METHODS, *SUBJECT_MEAN_METHODS, *FIT_ROWS) if label in summary["all_trials"][variant]
        ]
        lines.append("trial".ljust(34) + "".join(label[:14].rjust(15) for label in labels))
        for trial, row in table.items():
            lines.append(
                trial[:33].ljust(34)
                + "".join(
                    (f"{row[label]['same_model_deg']:.2f}" if row[label]["same_model_deg"] is not None else "-").rjust(
                        15
                    )
                    for label in labels
                )
            )
        overall = summary["all_trials"][variant]
        lines.append(
            "all trials".ljust(34)
            + "".join(
                (
                    f"{overall[label]['same_model_deg']:.2f}" if overall[label]["same_model_deg"] is not None else "-"
                ).rjust(15)
                for label in labels
            )
        )
    if summary.get("control"):
        lines.append(
            "simulated control: " + ", ".join(f"{k} {v:.2f}" for k, v in summary["control"].items() if v is not None)
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
