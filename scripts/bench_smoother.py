"""Benchmark of the factor-graph smoothers against the paper's EKFs (issue 5 targets).

On simulated ``paper2021`` sessions (default 60 s, seeds 1–5), every method runs on
the same sessions, side by side:

- accuracy: per-DoF RMSD (deg / cm) and the mean over the 15 angles and the
  3 pelvis translations (:func:`gaitsam.gait.metrics.joint_errors`, first second
  skipped for filter convergence);
- throughput: wall time and CPU time (the machine is shared: CPU time is the
  steadier figure), frames per second, real-time factor;
- peak memory: each (seed, method) runs in its own process, whose peak RSS is
  reported;
- robustness (batch, and the EKFs for reference): a complete occlusion of one unit
  for 2 s (extra mean RMSD over that interval) and 10 % of marker observations
  replaced by their other planar-pose (IPPE) solution (extra mean RMSD);
- online latency of ``isam2`` / ``fixed-lag`` per camera frame (p50/p95/p99), when
  :mod:`gaitsam.estimators.incremental` is installed.

Writes ``scripts/results/bench_smoother.json`` atomically.

Usage::

    python scripts/bench_smoother.py --seeds 1 2 3 4 5 --duration 60
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import datetime as dt
import json
import multiprocessing as mp
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
OFFLINE_METHODS = ("batch", "batch-fast", "fg-fs", "ekf-fs", "ekf-ca", "ekf-ca-tuned")
DEFAULT_METHODS = ("batch", "batch-fast", "ekf-fs", "ekf-ca", "ekf-ca-tuned")
VARIANTS = {"ekf-ca-tuned": ("ekf-ca", "ekf-ca-tuned.toml")}
"""Labels that name a registered method with one of the shipped configs (``--methods``): EKF-CA
with the project's tuning is the paper's filter the other methods are compared with."""
ONLINE_METHODS = ("isam2", "fixed-lag")
OCCLUDED_UNIT = "heel_r"
SKIP_S = 1.0


def _errors(traj, session, t0: float | None = None, t1: float | None = None) -> dict:
    from gaitsam.gait.metrics import joint_errors

    offset = session.imu_to_camera_offset or 0.0
    t_ref, q_ref = session.truth.t + offset, session.truth.q
    if t0 is not None:
        keep = (t_ref >= t0) & (t_ref <= t1)
        t_ref, q_ref = t_ref[keep], q_ref[keep]
    e = joint_errors(traj.t, traj.q, t_ref, q_ref, skip_s=SKIP_S if t0 is None else 0.0)
    return {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "mean_angle_cc": e["mean_angle_cc"],
        "per_dof_rmsd": {name: value["rmsd"] for name, value in e.items() if isinstance(value, dict)},
    }


def occlude(session, unit: str, t0: float, t1: float):
    """Copy of ``session`` with every observation of ``unit`` in [t0, t1) removed."""
    out = copy.copy(session)
    m = session.markers
    out.markers = m.select(~((m.unit == unit) & (m.t >= t0) & (m.t < t1)))
    return out


def flip(session, fraction: float, seed: int):
    """Copy of ``session`` where ``fraction`` of the observations swap main and alternative poses."""
    out = copy.copy(session)
    m = session.markers
    rng = np.random.default_rng([seed, 99])
    has_alt = np.all(np.isfinite(m.alt_position), axis=1)
    pick = has_alt & (rng.random(len(m)) < fraction / max(has_alt.mean(), 1e-9))
    swapped = m.select(np.arange(len(m)))
    swapped.position[pick], swapped.alt_position[pick] = m.alt_position[pick], m.position[pick]
    swapped.quaternion[pick], swapped.alt_quaternion[pick] = m.alt_quaternion[pick], m.quaternion[pick]
    swapped.reproj_error[pick], swapped.alt_reproj_error[pick] = m.alt_reproj_error[pick], m.reproj_error[pick]
    out.markers = swapped
    return out, int(pick.sum())


def _children_cpu() -> float:
    """CPU seconds of this process's finished child processes."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _make(label: str):
    """The estimator a method label names: a registered method, or one of :data:`VARIANTS`."""
    from importlib import resources

    from gaitsam.estimators.registry import make_estimator

    if label not in VARIANTS:
        return make_estimator(label)
    method, config = VARIANTS[label]
    with resources.as_file(resources.files("gaitsam") / "configs" / config) as path:
        estimator = make_estimator(method, config=path)
    estimator.name = label
    return estimator


def run_offline(folder: str, method: str, variant: str, seed: int) -> dict:
    """One (session, method, variant) in this (child) process."""
    from threadpoolctl import threadpool_limits

    from gaitsam import pipeline
    from gaitsam.session import Session

    session = Session.load(folder)
    duration = float(session.truth.t[-1])
    info: dict = {"method": method, "variant": variant, "seed": seed}
    # The occlusion interval; nominal runs report their RMSD over it too, as the reference.
    interval = (0.5 * duration - 1.0, 0.5 * duration + 1.0)
    if variant == "occlusion":
        session = occlude(session, OCCLUDED_UNIT, *interval)
        info["occlusion"] = {"unit": OCCLUDED_UNIT, "t0": interval[0], "t1": interval[1]}
    elif variant == "flips":
        session, n = flip(session, 0.10, seed)
        info["flipped_observations"] = n
    with threadpool_limits(1):
        estimator = _make(method)
        start, cpu_start, children_start = time.perf_counter(), time.process_time(), _children_cpu()
        traj = pipeline.estimate(session, estimator)
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu_start
        # The batch smoother may solve its windows in worker processes: count their CPU too.
        children_cpu = _children_cpu() - children_start
    n_frames = int(np.unique(session.markers.frame).size)
    info.update(
        {
            "wall_s": wall,
            # CPU seconds of this process and its workers: the machine is shared, so wall time is noisy.
            "cpu_s": cpu + children_cpu,
            "worker_cpu_s": children_cpu,
            "load_average_1min": os.getloadavg()[0],
            "frames": n_frames,
            "frames_per_s": n_frames / wall,
            "real_time_factor": duration / wall,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            # Largest worker process (0 when the method ran in this process alone).
            "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0,
            "accuracy": _errors(traj, session),
        }
    )
    info["accuracy_interval"] = _errors(traj, session, *interval)
    if method.startswith("batch"):
        info["diagnostics"] = {k: v for k, v in traj.diagnostics.items() if not isinstance(v, np.ndarray)}
        std = traj.q_std()
        if std is not None:
            info["median_q_std_deg"] = float(np.rad2deg(np.median(std[:, 6:])))
    return info


def run_online(folder: str, method: str, seed: int) -> dict:
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator
    from gaitsam.session import CameraFrame, Session

    session = Session.load(folder)
    latencies, cpu_latencies = [], []
    with threadpool_limits(1):
        estimator = make_estimator(method)
        online = estimator.online(session)
        start = time.perf_counter()
        for item in session.measurement_stream():
            t, c = time.perf_counter(), time.process_time()
            online.push(item)
            if isinstance(item, CameraFrame):
                latencies.append(time.perf_counter() - t)
                cpu_latencies.append(time.process_time() - c)
        traj = online.finish()
        wall = time.perf_counter() - start
    lat = np.asarray(latencies) * 1e3
    cpu_lat = np.asarray(cpu_latencies) * 1e3
    third = max(1, lat.size // 3)
    return {
        "method": method,
        "variant": "online",
        "seed": seed,
        "wall_s": wall,
        "latency_ms": {
            "p50": float(np.percentile(lat, 50)),
            "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
            "p95_first_third": float(np.percentile(lat[:third], 95)),
            "p95_last_third": float(np.percentile(lat[-third:], 95)),
        },
        # CPU time of each update: what the method costs, free of the other processes on the machine.
        "cpu_latency_ms": {
            "p50": float(np.percentile(cpu_lat, 50)),
            "p95": float(np.percentile(cpu_lat, 95)),
            "p99": float(np.percentile(cpu_lat, 99)),
            "p95_first_third": float(np.percentile(cpu_lat[:third], 95)),
            "p95_last_third": float(np.percentile(cpu_lat[-third:], 95)),
        },
        "load_average_1min": os.getloadavg()[0],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "accuracy": _errors(traj, session),
    }


def _summary(results: list[dict]) -> dict:
    out: dict = {}
    base = [r for r in results if r.get("variant") == "nominal" and "accuracy" in r]
    for method in OFFLINE_METHODS:
        rows = [r for r in base if r["method"] == method]
        if not rows:
            continue
        per_dof = {
            name: float(np.mean([r["accuracy"]["per_dof_rmsd"][name] for r in rows]))
            for name in rows[0]["accuracy"]["per_dof_rmsd"]
        }
        out[method] = {
            "seeds": [r["seed"] for r in rows],
            "mean_angle_rmsd_deg": float(np.mean([r["accuracy"]["mean_angle_rmsd_deg"] for r in rows])),
            "mean_translation_rmsd_cm": float(np.mean([r["accuracy"]["mean_translation_rmsd_cm"] for r in rows])),
            "wall_s": float(np.mean([r["wall_s"] for r in rows])),
            "cpu_s": float(np.mean([r["cpu_s"] for r in rows])) if all("cpu_s" in r for r in rows) else None,
            "frames_per_s": float(np.mean([r["frames_per_s"] for r in rows])),
            "peak_rss_mb": float(np.max([r["peak_rss_mb"] for r in rows])),
            "per_dof_rmsd": per_dof,
        }
    targets = {}
    for smoother in ("batch", "batch-fast"):
        if smoother not in out or "ekf-fs" not in out:
            continue
        b, fs = out[smoother], out["ekf-fs"]
        better = {
            name: min(out[m]["per_dof_rmsd"][name] for m in ("ekf-fs", "ekf-ca", "ekf-ca-tuned") if m in out)
            for name in b["per_dof_rmsd"]
        }
        targets[smoother] = {
            "over_ekf_fs": b["mean_angle_rmsd_deg"] / fs["mean_angle_rmsd_deg"],
            "ratio_target_0.6_met": b["mean_angle_rmsd_deg"] <= 0.6 * fs["mean_angle_rmsd_deg"],
            "absolute_under_2.5_deg": b["mean_angle_rmsd_deg"] < 2.5,
            "pelvis_translations_under_0.5_cm": b["mean_translation_rmsd_cm"] < 0.5,
            "dofs_worse_than_better_ekf": [n for n in better if b["per_dof_rmsd"][n] > better[n]],
            "wall_under_15_s_mean": b["wall_s"] <= 15.0,
            "wall_under_15_s_every_seed": all(r["wall_s"] <= 15.0 for r in base if r["method"] == smoother),
            "cpu_under_15_s": b["cpu_s"] is not None and b["cpu_s"] <= 15.0,
        }
    if targets:
        out["targets"] = targets
    for method in ONLINE_METHODS:
        rows = [r for r in results if r.get("variant") == "online" and r["method"] == method and "latency_ms" in r]
        if not rows:
            continue
        entry: dict = {
            "seeds": [r["seed"] for r in rows],
            "mean_angle_rmsd_deg": float(np.mean([r["accuracy"]["mean_angle_rmsd_deg"] for r in rows])),
            "mean_translation_rmsd_cm": float(np.mean([r["accuracy"]["mean_translation_rmsd_cm"] for r in rows])),
            "peak_rss_mb": float(np.max([r["peak_rss_mb"] for r in rows])),
        }
        for clock in ("latency_ms", "cpu_latency_ms"):
            if all(clock in r for r in rows):
                entry[clock] = {
                    p: {
                        "mean_over_seeds": float(np.mean([r[clock][p] for r in rows])),
                        "worst_seed": float(np.max([r[clock][p] for r in rows])),
                    }
                    for p in ("p50", "p95", "p99")
                }
                # Growth with trial length: p95 of the last third over the first third.
                entry[clock]["p95_last_over_first_third"] = float(
                    np.max([r[clock]["p95_last_third"] / r[clock]["p95_first_third"] for r in rows])
                )
        lat = entry.get("cpu_latency_ms", entry.get("latency_ms"))
        entry["targets"] = {
            "clock": "cpu" if "cpu_latency_ms" in entry else "wall",
            "p95_under_8_ms_worst_seed": lat["p95"]["worst_seed"] <= 8.0,
            "p99_under_16.7_ms_worst_seed": lat["p99"]["worst_seed"] <= 16.7,
            "no_growth_last_over_first_third_under_1.25": lat["p95_last_over_first_third"] < 1.25,
        }
        out.setdefault("online", {})[method] = entry
    for variant, key in (("occlusion", "accuracy_interval"), ("flips", "accuracy")):
        for method in OFFLINE_METHODS:
            extra = []
            for r in results:
                if r.get("variant") != variant or r["method"] != method:
                    continue
                nominal = [
                    n
                    for n in results
                    if n.get("variant") == "nominal" and n["method"] == method and n["seed"] == r["seed"]
                ]
                if not nominal:
                    continue
                extra.append(r[key]["mean_angle_rmsd_deg"] - nominal[0][key]["mean_angle_rmsd_deg"])
            if extra:
                out.setdefault("robustness", {}).setdefault(variant, {})[method] = {
                    "extra_mean_angle_rmsd_deg": float(np.mean(extra)),
                    "per_seed": extra,
                }
    return out


def _write(path: Path, args, online_available: bool, results: list[dict], complete: bool) -> dict:
    from gaitsam.io.atomic import atomic_write_text

    doc = {
        "script": "scripts/bench_smoother.py",
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "complete": complete,
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": mp.cpu_count()},
        "preset": "paper2021",
        "duration_s": args.duration,
        "seeds": args.seeds,
        "skip_s": SKIP_S,
        "online_available": online_available,
        "summary": _summary(results),
        "runs": results,
    }
    atomic_write_text(path, json.dumps(doc, indent=2, default=float) + "\n")
    return doc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=OFFLINE_METHODS)
    parser.add_argument("--robustness-seeds", type=int, nargs="*", default=None, help="default: all seeds")
    parser.add_argument("--robustness-methods", nargs="*", default=["batch"])
    parser.add_argument("--online-seeds", type=int, nargs="*", default=None, help="default: all seeds")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_smoother.json")
    args = parser.parse_args(argv)

    from gaitsam.sim.simulate import simulate_session

    robust_seeds = args.seeds if args.robustness_seeds is None else args.robustness_seeds
    online_available = True
    try:
        import gaitsam.estimators.incremental as incremental

        online_methods = [
            m
            for m in ONLINE_METHODS
            if hasattr(incremental, {"isam2": "Isam2Smoother", "fixed-lag": "FixedLagSmoother"}[m])
        ]
    except ModuleNotFoundError:
        online_available, online_methods = False, []

    results: list[dict] = []
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            folder = str(Path(tmp) / f"seed{seed}")
            t = time.perf_counter()
            simulate_session("paper2021", duration=args.duration, seed=seed).save(folder)
            print(f"seed {seed}: simulated {args.duration:.0f} s in {time.perf_counter() - t:.1f} s", flush=True)
            jobs = [(run_offline, (folder, m, "nominal", seed)) for m in args.methods]
            if seed in robust_seeds:
                jobs += [
                    (run_offline, (folder, m, v, seed)) for m in args.robustness_methods for v in ("occlusion", "flips")
                ]
            if args.online_seeds is None or seed in args.online_seeds:
                jobs += [(run_online, (folder, m, seed)) for m in online_methods]
            for fn, job_args in jobs:
                # One fresh process per run: its peak RSS is that run's alone.
                with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    try:
                        r = pool.submit(fn, *job_args).result()
                    except Exception as e:  # a failing method must not hide the others' numbers
                        r = {
                            "method": job_args[1],
                            "variant": job_args[2] if fn is run_offline else "online",
                            "seed": seed,
                            "error": f"{type(e).__name__}: {e}",
                        }
                results.append(r)
                acc = r.get("accuracy", {}).get("mean_angle_rmsd_deg")
                print(
                    f"  {r['method']:9s} {r['variant']:9s} "
                    + (
                        f"{acc:6.2f} deg  {r['wall_s']:6.1f} s wall  {r.get('cpu_s', float('nan')):6.1f} s CPU"
                        f"  {r['peak_rss_mb']:6.0f} MB"
                        if acc is not None
                        else r.get("error", "")
                    ),
                    flush=True,
                )
                # A partial file (marked incomplete) after every run survives an interruption.
                _write(args.out, args, online_available, results, complete=False)
    doc = _write(args.out, args, online_available, results, complete=True)
    print(json.dumps(doc["summary"], indent=2, default=float))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
