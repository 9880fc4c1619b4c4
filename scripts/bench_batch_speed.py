"""Throughput of the batch factor-graph smoother, serial against parallel windows (issue 5).

Target: a 60 s ``paper2021`` trial smoothed in at most 15 s of wall time on a
2-core machine (≥ 4× real time), marginal covariances of q included, with the
accuracy of the serial solve.

For each seed, the same simulated session is smoothed twice, each time in a fresh
process (so that peak memory is that run's own):

- ``serial``: ``batch.workers = 1``, one window for 60 s;
- ``parallel``: ``batch.workers = N`` (N = ``--workers``, default every
  available CPU), the trial cut into N windows solved in forked worker processes.

Reported per run: wall and CPU time (this process plus the window workers), split
into build (initial trajectory and factors), solve (Levenberg–Marquardt) and
covariance, both summed over windows (CPU) and along the slowest window (wall);
frames per second and real-time factor; peak RSS of the run's process and of its
largest window worker; the 1-minute load average before and after (the machine is
shared: CPU time is the steadier figure, and a parallel wall time is only
meaningful when the load is low); and the mean angle RMSD (first second skipped,
as ``bench_smoother``), so that the reader sees the accuracy of both.

Writes ``scripts/results/bench_batch_speed.json`` atomically.

``--optimizer-trap`` instead measures GTSAM's own ``LevenbergMarquardtOptimizer``
against the batch smoother's Python-driven loop (:mod:`gaitsam.estimators.lm`) on the
same windows (the first ``--trap-windows`` seconds of seed ``--seeds[0]``): the Python
residuals (kinematic link, knee limit) enter GTSAM's optimiser as ``CustomFactor``\\ s,
which it hands a copy of the whole ``Values`` at every call.  Per window: wall and CPU
time, iterations and final error of both, and the 60 s trial's two 32 s windows
extrapolated from the per-iteration cost's growth (quadratic in the window for the
copies).  Writes ``scripts/results/bench_batch_speed_optimizer.json``.

Usage::

    python scripts/bench_batch_speed.py --seeds 1 2 3 --duration 60
    python scripts/bench_batch_speed.py --optimizer-trap --seeds 1 --trap-windows 1 2 4
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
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
SKIP_S = 1.0
TARGET_WALL_S = 15.0
STAGES = ("build", "solve", "covariance")


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_one(folder: str, seed: int, mode: str, workers: int, overrides: dict | None = None) -> dict:
    """Smooth the session in ``folder`` once (in this fresh process) and measure it.

    ``overrides`` (config fields, e.g. ``{"batch.relative_tolerance": 3e-3}``) go to the
    batch smoother beside the worker count.
    """
    # Module imports are not smoothing work: scipy.signal (0.3–0.7 s, the initial
    # trajectory's filter) is imported here as gtsam and pinocchio already are; a gaitsam
    # pipeline imports it anyway for the gait events.
    import scipy.signal  # noqa: F401
    from threadpoolctl import threadpool_limits

    from gaitsam import pipeline
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.gait.metrics import joint_errors
    from gaitsam.session import Session

    session = Session.load(folder)
    duration = float(session.truth.t[-1] - session.truth.t[0])
    load_before = os.getloadavg()[0]
    # One BLAS thread per process, as bench_smoother: the parallelism under test is the windows'.
    with threadpool_limits(1):
        smoother = make_estimator("batch", overrides={**(overrides or {}), "batch.workers": workers})
        start, cpu_start, children_start = time.perf_counter(), time.process_time(), _children_cpu()
        traj = pipeline.estimate(session, smoother)
        wall = time.perf_counter() - start
        own_cpu = time.process_time() - cpu_start
        # The window workers have exited (their pool is shut down): their CPU is in RUSAGE_CHILDREN.
        worker_cpu = _children_cpu() - children_start
    load_after = os.getloadavg()[0]
    windows = smoother.windows_
    offset = session.imu_to_camera_offset or 0.0
    errors = joint_errors(traj.t, traj.q, session.truth.t + offset, session.truth.q, skip_s=SKIP_S)
    n = len(traj)
    slowest = max(windows, key=lambda w: w["build_s"] + w["solve_s"] + w["covariance_s"])
    std = traj.q_std()
    return {
        "seed": seed,
        "mode": mode,
        "workers_requested": workers,
        "overrides": dict(overrides or {}),
        "workers_used": int(traj.diagnostics["workers"]),
        "windows": [(w["k0"], w["k1"]) for w in windows],
        "iterations": [w["iterations"] for w in windows],
        "converged": bool(traj.diagnostics["converged"]),
        "frames": n,
        "duration_s": duration,
        "wall_s": wall,
        "cpu_s": own_cpu + worker_cpu,
        "parent_cpu_s": own_cpu,
        "worker_cpu_s": worker_cpu,
        # CPU of each stage summed over windows (whichever process solved them).
        "cpu_by_stage_s": {stage: float(sum(w[f"{stage}_cpu_s"] for w in windows)) for stage in STAGES},
        # Wall time of each stage in the slowest window: the critical path when windows run at once.
        "wall_by_stage_slowest_window_s": {stage: float(slowest[f"{stage}_s"]) for stage in STAGES},
        "wall_by_stage_summed_s": {stage: float(sum(w[f"{stage}_s"] for w in windows)) for stage in STAGES},
        # What the parent does besides waiting for windows: graph builder set-up, forking, assembly.
        "outside_windows_wall_s": wall
        - (
            sum(slowest[f"{s}_s"] for s in STAGES)
            if traj.diagnostics["workers"] > 1
            else sum(w[f"{s}_s"] for w in windows for s in STAGES)
        ),
        "window_cpu_s": [float(sum(w[f"{s}_cpu_s"] for s in STAGES)) for w in windows],
        # With a core per process and nothing else running (this machine is shared), the
        # wall time would be the parent's CPU (set-up, forking, assembly) plus the slowest
        # window's CPU: a projection from CPU times, reported beside the measured wall.
        "projected_unloaded_wall_s": (
            own_cpu + max(float(sum(w[f"{s}_cpu_s"] for s in STAGES)) for w in windows)
            if traj.diagnostics["workers"] > 1
            else own_cpu
        ),
        "frames_per_s": n / wall,
        "real_time_factor": duration / wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0,
        "load_average_1min_before": load_before,
        "load_average_1min_after": load_after,
        "mean_angle_rmsd_deg": float(errors["mean_angle_rmsd_deg"]),
        "mean_translation_rmsd_cm": float(errors["mean_translation_rmsd_cm"]),
        "covariance_finite": bool(np.all(np.isfinite(traj.q_cov))),
        "median_angle_std_deg": float(np.rad2deg(np.median(std[:, 6:]))),
        "q": traj.q.tolist(),
    }


def optimizer_trap(folder: str, window_s: float) -> dict:
    """GTSAM's ``LevenbergMarquardtOptimizer`` and the own loop on the first ``window_s`` of a session."""
    import gtsam
    import scipy.signal  # noqa: F401
    from gaitsam.factors import adapter
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.problem import offline_problem
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.estimators.smoother import build_window, solve
    from gaitsam.pipeline import preprocessing_stages
    from gaitsam.session import Session

    data = Session.load(folder).input()
    cfg = make_estimator("batch", overrides={"batch.workers": 1}).config
    for stage in preprocessing_stages(cfg):
        data, _ = stage.apply(data, None)
    with threadpool_limits(1):
        problem, nodes = offline_problem(data, cfg)
        k0, k1 = nodes.nodes.index_range(float(nodes.nodes.t[0]), float(nodes.nodes.t[0]) + window_s)
        times = np.asarray([problem.times[k] for k in range(k0, k1)])
        Q0, V0 = problem.initial.trajectory(times, k0, k1)
        window = build_window(problem, k0, k1, Q0, V0)
        start, cpu = time.perf_counter(), time.process_time()
        _, _, report = solve(window, cfg, cfg.batch.max_iterations)
        own = {
            "wall_s": time.perf_counter() - start,
            "cpu_s": time.process_time() - cpu,
            "iterations": report.iterations,
            "final_error": report.final_error,
        }
        graph = gtsam.NonlinearFactorGraph(window.graph)
        for r in window.residuals:
            graph.add(adapter.custom_factor(r))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.batch.max_iterations)
        params.setRelativeErrorTol(cfg.batch.relative_tolerance)
        params.setlambdaInitial(cfg.batch.lambda_initial)
        params.setlambdaUpperBound(cfg.batch.lambda_max)
        start, cpu = time.perf_counter(), time.process_time()
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, window.values, params)
        result = optimizer.optimize()
        gtsam_run = {
            "wall_s": time.perf_counter() - start,
            "cpu_s": time.process_time() - cpu,
            "iterations": int(optimizer.iterations()),
            "final_error": float(graph.error(result)),
        }
    return {
        "window_s": window_s,
        "nodes": k1 - k0,
        "variables": int(window.values.size()),
        "python_residuals": len(window.residuals),
        "own_lm": own,
        "gtsam_lm": gtsam_run,
        "cpu_ratio_gtsam_over_own": gtsam_run["cpu_s"] / own["cpu_s"],
        "cpu_per_iteration_s": {
            "own_lm": own["cpu_s"] / max(own["iterations"], 1),
            "gtsam_lm": gtsam_run["cpu_s"] / max(gtsam_run["iterations"], 1),
        },
    }


def _trap_main(args) -> int:
    from bench_common import provenance
    from gaitsam.io.atomic import atomic_write_text
    from gaitsam.sim.simulate import simulate_session

    runs = []
    ctx = mp.get_context("spawn")
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        folder = str(Path(tmp) / f"seed{args.seeds[0]}")
        simulate_session("paper2021", duration=max(args.trap_windows) + 2.0, seed=args.seeds[0]).save(folder)
        for window_s in args.trap_windows:
            with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                r = pool.submit(optimizer_trap, folder, window_s).result()
            r["load_average_1min_after"] = os.getloadavg()[0]
            runs.append(r)
            print(
                f"{window_s:g} s ({r['nodes']} nodes): own LM {r['own_lm']['cpu_s']:.2f} s cpu "
                f"({r['own_lm']['iterations']} it), GTSAM LM {r['gtsam_lm']['cpu_s']:.2f} s cpu "
                f"({r['gtsam_lm']['iterations']} it), ratio {r['cpu_ratio_gtsam_over_own']:.1f}",
                flush=True,
            )
    # Per-iteration CPU of GTSAM's optimiser grows with the window squared (a Values copy per
    # Python factor call): fit a·n + b·n² over the windows and extrapolate to a 32 s window.
    n = np.array([r["nodes"] for r in runs], dtype=float)
    per_it = np.array([r["cpu_per_iteration_s"]["gtsam_lm"] for r in runs])
    coef, *_ = np.linalg.lstsq(np.column_stack([n, n**2]), per_it, rcond=None)
    n32 = 32.0 * n[-1] / runs[-1]["window_s"]
    summary = {
        "gtsam_cpu_per_iteration_fit_s": {"per_node": float(coef[0]), "per_node_squared": float(coef[1])},
        "gtsam_cpu_per_iteration_32s_window_extrapolated_s": float(coef[0] * n32 + coef[1] * n32**2),
        "own_cpu_per_iteration_largest_window_s": runs[-1]["cpu_per_iteration_s"]["own_lm"],
        "final_error_gtsam_over_own": [r["gtsam_lm"]["final_error"] / r["own_lm"]["final_error"] for r in runs],
    }
    document = {
        "benchmark": "GTSAM's LevenbergMarquardtOptimizer against the own LM loop (Python residuals as CustomFactor)",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "preset": "paper2021",
        "seed": args.seeds[0],
        "load_average_1min_before": load_before,
        "provenance": provenance("paper2021"),
        "summary": summary,
        "runs": runs,
    }
    atomic_write_text(args.trap_output, json.dumps(document, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


def _summary(runs: list[dict]) -> dict:
    out: dict = {}
    for mode in ("serial", "parallel"):
        rs = [r for r in runs if r["mode"] == mode]
        if not rs:
            continue
        out[mode] = {
            "wall_s_mean": float(np.mean([r["wall_s"] for r in rs])),
            "wall_s_max": float(np.max([r["wall_s"] for r in rs])),
            "cpu_s_mean": float(np.mean([r["cpu_s"] for r in rs])),
            "real_time_factor_mean": float(np.mean([r["real_time_factor"] for r in rs])),
            "mean_angle_rmsd_deg_mean": float(np.mean([r["mean_angle_rmsd_deg"] for r in rs])),
            "load_average_1min_max": float(np.max([r["load_average_1min_after"] for r in rs])),
            "projected_unloaded_wall_s_max": float(np.max([r["projected_unloaded_wall_s"] for r in rs])),
        }
    by_seed: dict[int, dict] = {}
    for r in runs:
        by_seed.setdefault(r["seed"], {})[r["mode"]] = r
    pairs = [v for v in by_seed.values() if {"serial", "parallel"} <= set(v)]
    if pairs:
        out["parallel_minus_serial_rmsd_deg"] = {
            str(p["serial"]["seed"]): p["parallel"]["mean_angle_rmsd_deg"] - p["serial"]["mean_angle_rmsd_deg"]
            for p in pairs
        }
        out["parallel_vs_serial_q_rms_diff_deg"] = {
            str(p["serial"]["seed"]): float(
                np.rad2deg(np.sqrt(np.mean((np.array(p["parallel"]["q"]) - np.array(p["serial"]["q"]))[:, 6:] ** 2)))
            )
            for p in pairs
        }
        out["speed_up_wall"] = float(np.mean([p["serial"]["wall_s"] / p["parallel"]["wall_s"] for p in pairs]))
    if "parallel" in out:
        out["target_wall_s"] = TARGET_WALL_S
        out["parallel_meets_target"] = bool(all(r["wall_s"] <= TARGET_WALL_S for r in runs if r["mode"] == "parallel"))
        out["parallel_projection_meets_target"] = bool(
            all(r["projected_unloaded_wall_s"] <= TARGET_WALL_S for r in runs if r["mode"] == "parallel")
        )
    return out


def main(argv: list[str] | None = None) -> int:
    from bench_common import provenance
    from gaitsam.estimators.windows import available_cpus
    from gaitsam.io.atomic import atomic_write_text
    from gaitsam.sim.simulate import simulate_session

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=0, help="parallel worker count (0: every available CPU)")
    parser.add_argument("--modes", nargs="+", default=["serial", "parallel"], choices=["serial", "parallel"])
    parser.add_argument("--output", type=Path, default=RESULTS / "bench_batch_speed.json")
    parser.add_argument("--optimizer-trap", action="store_true", help="GTSAM's LM against the own loop instead")
    parser.add_argument("--trap-windows", type=float, nargs="+", default=[1.0, 2.0, 4.0], help="window lengths (s)")
    parser.add_argument("--trap-output", type=Path, default=RESULTS / "bench_batch_speed_optimizer.json")
    args = parser.parse_args(argv)
    if args.optimizer_trap:
        return _trap_main(args)
    parallel_workers = args.workers or available_cpus()

    runs: list[dict] = []
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            folder = str(Path(tmp) / f"seed{seed}")
            simulate_session("paper2021", duration=args.duration, seed=seed).save(folder)
            for mode in args.modes:
                workers = 1 if mode == "serial" else parallel_workers
                # A fresh process per run: its peak RSS is that run's alone.
                with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    result = pool.submit(run_one, folder, seed, mode, workers).result()
                runs.append(result)
                print(
                    f"seed {seed} {mode:8s}: wall {result['wall_s']:5.1f} s, cpu {result['cpu_s']:5.1f} s "
                    f"(build {result['cpu_by_stage_s']['build']:.1f}, solve {result['cpu_by_stage_s']['solve']:.1f}, "
                    f"cov {result['cpu_by_stage_s']['covariance']:.1f}), {result['real_time_factor']:.1f}x real time, "
                    f"RMSD {result['mean_angle_rmsd_deg']:.3f} deg, load {result['load_average_1min_after']:.2f}, "
                    f"unloaded projection {result['projected_unloaded_wall_s']:.1f} s",
                    flush=True,
                )
    summary = _summary(runs)
    for r in runs:
        del r["q"]  # compared in the summary; too long to keep
    document = {
        "benchmark": "batch smoother throughput, serial vs parallel windows",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "preset": "paper2021",
        "duration_s": args.duration,
        "seeds": args.seeds,
        "parallel_workers": parallel_workers,
        "machine": {
            "cpus_available": available_cpus(),
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "blas_threads_per_process": 1,
        },
        "provenance": provenance("paper2021"),
        "summary": summary,
        "runs": runs,
    }
    atomic_write_text(args.output, json.dumps(document, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
