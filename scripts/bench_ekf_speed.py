"""Speed of EKF-FS and EKF-CA on simulated paper2021 sessions, and their estimates against a reference.

For each seed, simulate a treadmill trial (``gaitsam.sim.simulate_session``, not timed),
then run each filter's offline estimate (``Estimator.estimate``: the measurement stream,
the step schedule and every filter step) and record CPU time (``time.process_time``),
wall time, the machine's load average and the real-time factor (trial duration / CPU
time, and / wall time), and each estimate's mean angle RMSD against the simulated truth.  Before the timed runs, one untimed estimate per method on a 2 s trial
loads the filters' compiled kernels (numba's on-disk cache; a fresh checkout compiles them first):
its CPU time is recorded as ``warm_up_cpu_seconds``, a one-off cost per process.

The speed-up must not change the estimate: ``--save-reference`` stores the joint
trajectories q(t) of the code as it is (``scripts/results/ekf_speed_reference.npz``,
with its commit); every later run compares its estimate with them at the same step
times and records max |Δq| (rad; the target is ≤ 1e-9).  The reference is refused when
the simulated session differs from the one it was made on (the preset's SHA-1 and a
checksum of the simulated measurements are stored with it, and the SHA-1 of the config file
for ``ekf-ca-tuned``).

``ekf-ca-tuned`` is EKF-CA with the project's tuning (``scripts/results/ekf_ca_tuned.toml``).  At
the paper's V_opt (``ekf-ca``) a relative change of 4.4e-16 in P_0 moves EKF-CA's estimate by
radians (``scripts/bench_ekf_ca_vopt_chaos.py``), so at V_opt "the same estimate" means bit for bit;
with the tuning the same change moves it by 3e-13 rad, so the tuned filter is where a change of
EKF-CA's arithmetic is checked to 1e-9 rad.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_ekf_speed.py --save-reference   # once, before a change
    nice -n 10 .venv/bin/python scripts/bench_ekf_speed.py                    # after: timing + max |Δq|

The code before a change can be timed beside it at the same machine load by running this script with
another checkout's ``src`` first on ``PYTHONPATH`` (``gaitsam_source`` in the JSON says which ran), e.g.
``git archive 35ac0f4 src | tar -x -C /tmp/base && ln -s "$PWD/data" /tmp/base/data`` then
``PYTHONPATH=/tmp/base/src .venv/bin/python scripts/bench_ekf_speed.py --out … --note "before"``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

import gaitsam
from bench_common import load_sim_config, provenance
from gaitsam.estimators.registry import make_estimator
from gaitsam.gait.metrics import joint_errors
from gaitsam.io.atomic import atomic_write_bytes, atomic_write_text
from gaitsam.sim import simulate_session

RESULTS = Path(__file__).resolve().parent / "results"
REFERENCE = RESULTS / "ekf_speed_reference.npz"
TUNED_CA = RESULTS / "ekf_ca_tuned.toml"
METHODS = {"ekf-fs": ("ekf-fs", None), "ekf-ca": ("ekf-ca", None), "ekf-ca-tuned": ("ekf-ca", TUNED_CA)}
"""Benchmarked filters: (registered method, config).  ``ekf-ca-tuned`` is EKF-CA with the project's
tuning: at the paper's V_opt EKF-CA's estimate is chaotic in the last bit (README, "EKF speed"), so
a change of its arithmetic is checked to 1e-9 rad on the tuned filter, the same code path."""
TARGET_REAL_TIME = {"ekf-fs": 20.0, "ekf-ca": 40.0, "ekf-ca-tuned": 40.0}
"""Issue 15's targets: times real time on CPU."""
TOLERANCE_RAD = 1e-9


def config_sha1(method: str) -> str:
    """SHA-1 of the method's config file ("" for the registered defaults): the reference's other input."""
    config = METHODS[method][1]
    return hashlib.sha1(config.read_bytes()).hexdigest() if config is not None else ""


def session_checksum(session) -> str:
    """SHA-1 of the simulated measurements (IMU samples and marker poses): the reference's input."""
    h = hashlib.sha1()
    for item in session.measurement_stream():
        h.update(np.float64(item.t).tobytes())
        if hasattr(item, "observations"):
            obs = item.observations
            h.update(np.ascontiguousarray(obs.position, dtype=float).tobytes())
            h.update(np.ascontiguousarray(obs.quaternion, dtype=float).tobytes())
        else:
            h.update(np.asarray(item.acc, dtype=float).tobytes())
            h.update(np.asarray(item.gyro, dtype=float).tobytes())
    return h.hexdigest()


def load_reference(path: Path) -> dict:
    if not path.is_file():
        return {}
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def compare(traj, reference: dict, key: str) -> dict:
    """max |Δq| (rad, over all joints, the pelvis translations in m) against the reference at the same steps."""
    t_ref, q_ref = reference.get(f"{key}/t"), reference.get(f"{key}/q")
    if t_ref is None:
        return {"reference": None}
    same_steps = t_ref.shape == traj.t.shape and bool(np.array_equal(t_ref, traj.t))
    if not same_steps:
        return {"reference": "present", "same_step_times": False, "max_abs_dq": None, "within_tolerance": False}
    dq = float(np.max(np.abs(traj.q - q_ref)))
    return {
        "reference": "present",
        "same_step_times": True,
        "max_abs_dq": dq,
        "within_tolerance": bool(dq <= TOLERANCE_RAD),
    }


def warm_up(sim_config, methods: list[str], seed: int, duration: float = 2.0) -> dict:
    """CPU seconds of one untimed estimate per method on a short trial, before the timed ones.

    The first estimate in a process loads the filters' compiled kernels from numba's on-disk cache
    (or compiles them, in a fresh checkout): a one-off cost per process, recorded here rather than
    charged to the first timed trial.
    """
    session = simulate_session(sim_config, duration=duration, seed=seed)
    out = {"trial_duration_s": duration}
    for method in methods:
        cpu = time.process_time()
        make_estimator(*METHODS[method]).estimate(session)
        out[method] = time.process_time() - cpu
    return out


def accuracy(traj, session) -> dict:
    """Mean RMSD of the 15 angles (deg) and of the pelvis translations (cm) against the simulated
    truth, after the first second: the check of a chaotic filter's estimate (EKF-CA at V_opt), which
    "the same estimate" cannot be for any change of arithmetic."""
    e = joint_errors(traj.t, traj.q, session.truth.times_on_camera_clock(), session.truth.q, skip_s=1.0)
    return {"mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"], "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"]}


def run_seed(sim_config, seed: int, duration: float, methods: list[str], reference: dict, repeats: int) -> tuple:
    session = simulate_session(sim_config, duration=duration, seed=seed)
    checksum = session_checksum(session)
    out: dict = {"seed": seed, "duration_s": duration, "session_sha1": checksum, "methods": {}}
    trajectories = {}
    for method in methods:
        key = f"seed{seed}/{method}"
        runs = []
        for _ in range(repeats):
            est = make_estimator(*METHODS[method])
            load_before = os.getloadavg()
            wall, cpu = time.perf_counter(), time.process_time()
            traj = est.estimate(session)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            runs.append({"cpu_seconds": cpu, "wall_seconds": wall, "load_before": load_before,
                         "load_after": os.getloadavg()})  # fmt: skip
        cpu = min(r["cpu_seconds"] for r in runs)
        entry = {
            "runs": runs,
            "cpu_seconds": cpu,
            "wall_seconds": min(r["wall_seconds"] for r in runs),
            "times_real_time_cpu": duration / cpu,
            "times_real_time_wall": duration / min(r["wall_seconds"] for r in runs),
            "target_times_real_time": TARGET_REAL_TIME.get(method),
            "n_steps": int(traj.diagnostics["n_steps"]),
            "step_time_median_ms": traj.diagnostics["step_time_median_ms"],
            "diverged": bool(traj.diagnostics["diverged"]),
            "vs_truth": accuracy(traj, session),
        }
        if reference and reference.get(f"{key}/session_sha1") is not None:
            if str(reference[f"{key}/session_sha1"]) != checksum:
                entry["estimate_vs_reference"] = {"reference": "different simulated session: not compared"}
            elif str(reference.get(f"{key}/config_sha1", "")) != config_sha1(method):
                entry["estimate_vs_reference"] = {"reference": "different config file: not compared"}
            else:
                entry["estimate_vs_reference"] = compare(traj, reference, key)
        else:
            entry["estimate_vs_reference"] = {"reference": None}
        out["methods"][method] = entry
        trajectories[key] = (traj.t, traj.q, checksum, config_sha1(method))
        cmp = entry["estimate_vs_reference"]
        print(
            f"seed {seed} {method}: {cpu:.2f} s CPU ({duration / cpu:.1f}x real time), "
            f"max |dq| {cmp.get('max_abs_dq')}, {entry['vs_truth']['mean_angle_rmsd_deg']:.2f} deg from the truth",
            flush=True,
        )
    return out, trajectories


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper2021")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--repeats", type=int, default=1, help="runs per trial and method; the fastest CPU time counts")
    ap.add_argument("--save-reference", action="store_true", help="store this code's estimates as the reference")
    ap.add_argument("--reference", type=Path, default=REFERENCE)
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_ekf_speed.json")
    ap.add_argument("--no-warm-up", action="store_true", help="time the first estimate with the kernels' loading")
    ap.add_argument("--note", default=None, help="what this run is (e.g. the code before a change, through PYTHONPATH)")
    args = ap.parse_args()
    sim_config = load_sim_config(args.preset)
    reference = {} if args.save_reference else load_reference(args.reference)
    if not args.save_reference and not reference:
        print(f"no reference at {args.reference}: estimates are not compared (run with --save-reference first)")
    prov = provenance(args.preset)
    report = {
        "what": "EKF-FS and EKF-CA speed (CPU, wall, real-time factor) and max |dq| against the reference estimates",
        **prov,
        "gaitsam_source": str(Path(gaitsam.__file__).parent),  # another checkout's src through PYTHONPATH
        "note": args.note,
        "reference_commit": str(reference.get("commit")) if reference else None,
        "tolerance_rad": TOLERANCE_RAD,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_start": os.getloadavg()},
        "preset": args.preset,
        "trials": [],
    }
    if not args.no_warm_up:
        report["warm_up_cpu_seconds"] = warm_up(sim_config, args.methods, args.seeds[0])
    saved: dict[str, np.ndarray] = {}
    for seed in args.seeds:
        out, trajectories = run_seed(sim_config, seed, args.duration, args.methods, reference, args.repeats)
        report["trials"].append(out)
        for key, (t, q, checksum, config) in trajectories.items():
            saved[f"{key}/t"], saved[f"{key}/q"], saved[f"{key}/session_sha1"] = t, q, np.array(checksum)
            saved[f"{key}/config_sha1"] = np.array(config)
    report["machine"]["load_end"] = os.getloadavg()
    report["summary"] = {}
    for method in args.methods:
        entries = [t["methods"][method] for t in report["trials"]]
        dqs = [e["estimate_vs_reference"].get("max_abs_dq") for e in entries]
        cpu = float(np.median([e["cpu_seconds"] for e in entries]))
        report["summary"][method] = {
            "cpu_seconds_per_trial_median": cpu,
            "wall_seconds_per_trial_median": float(np.median([e["wall_seconds"] for e in entries])),
            "times_real_time_cpu": args.duration / cpu,
            "target_times_real_time": TARGET_REAL_TIME.get(method),
            "meets_speed_target": bool(args.duration / cpu >= TARGET_REAL_TIME.get(method, np.inf)),
            "max_abs_dq_over_trials": None if None in dqs else float(max(dqs)),
            "mean_angle_rmsd_deg_vs_truth": [e["vs_truth"]["mean_angle_rmsd_deg"] for e in entries],
            "same_estimate": None if None in dqs else bool(max(dqs) <= TOLERANCE_RAD),
        }
    if args.save_reference:
        buf = io.BytesIO()
        np.savez_compressed(buf, commit=np.array(prov["commit"]), preset_sha1=np.array(str(prov["preset_sha1"])),
                            **saved)  # fmt: skip
        atomic_write_bytes(args.reference, buf.getvalue())
        print(f"reference estimates written to {args.reference}")
    atomic_write_text(args.out, json.dumps(report, indent=1))
    print(json.dumps(report["summary"], indent=1))


if __name__ == "__main__":
    main()
