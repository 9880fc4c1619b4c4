"""Benchmark of the online factor-graph smoothers, ``isam2`` and ``fixed-lag`` (issue 5).

On simulated ``paper2021`` sessions (default 60 s, seeds 1–5), each method streams
the session through ``push`` as a live system would, and the script reports:

- latency per camera frame: wall time of each ``push`` (p50/p95/p99/max), and the
  CPU time of the pushing thread over the same call (the machine is shared: CPU time
  is what the estimator costs, wall time what a user waits), overall and per 10 s
  block of the trial, to show whether the cost grows with the trial's length;
- accuracy against the truth (:func:`gaitsam.gait.metrics.joint_errors`, first
  second skipped): the filtered estimates (each frame's answer at once), the
  smoothed estimates released ``smoothed_lag_s`` later, and the final trajectory
  (``finish()``: iSAM2's full-history solution, or the fixed-lag window's);
- throughput (frames per second of wall time), peak memory of the run's process, and
  the machine's load average during the run.

Each (seed, method) runs in its own process, one after the other.  BLAS is pinned to
one thread (docs/engineering-notes.md).  Writes ``scripts/results/bench_online.json``
atomically.

Usage::

    python scripts/bench_online.py --seeds 1 2 3 4 5 --duration 60
    python scripts/bench_online.py --seeds 1 --duration 20 --config my_online.toml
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
import subprocess
import time
import tomllib
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
METHODS = ("fixed-lag", "isam2")
SKIP_S = 1.0
BLOCK_S = 10.0


def _percentiles(ms: np.ndarray) -> dict:
    if ms.size == 0:
        return {}
    return {
        "p50": float(np.percentile(ms, 50)),
        "p95": float(np.percentile(ms, 95)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
        "mean": float(ms.mean()),
    }


def _accuracy(t: np.ndarray, q: np.ndarray, session) -> dict:
    from gaitsam.gait.metrics import joint_errors

    # Estimates live on the camera clock; the truth on the IMU (true) clock.
    offset = float(session.truth.sensors.get("imu_to_camera_offset", session.imu_to_camera_offset or 0.0))
    e = joint_errors(np.asarray(t) - offset, np.asarray(q), session.truth.t, session.truth.q, skip_s=SKIP_S)
    return {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_angle_cc": e["mean_angle_cc"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "per_dof_rmsd": {name: value["rmsd"] for name, value in e.items() if isinstance(value, dict)},
    }


def run_one(method: str, seed: int, duration: float, config: str | None, overrides: dict | None = None) -> dict:
    """Simulate one session and stream it through one online method (in a fresh process)."""
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator
    from gaitsam.session import CameraFrame
    from gaitsam.sim import simulate_session

    with threadpool_limits(limits=1):
        session = simulate_session("paper2021", duration=duration, seed=seed)
        estimator = make_estimator(method, config, overrides)
        stream = estimator.online(session)
        load_before = os.getloadavg()[0]
        frame_t, wall_ms, cpu_ms = [], [], []
        filtered_t, filtered_q = [], []
        start = time.perf_counter()
        for item in session.measurement_stream():
            if isinstance(item, CameraFrame):
                w0, c0 = time.perf_counter(), time.thread_time()
                estimate = stream.push(item)
                c1, w1 = time.thread_time(), time.perf_counter()
                frame_t.append(item.t)
                wall_ms.append(1e3 * (w1 - w0))
                cpu_ms.append(1e3 * (c1 - c0))
                if estimate is not None:
                    filtered_t.append(estimate.t)
                    filtered_q.append(estimate.q)
            else:
                stream.push(item)
        stream_s = time.perf_counter() - start
        trajectory = stream.finish()
        total_s = time.perf_counter() - start
        load_after = os.getloadavg()[0]

    frame_t = np.asarray(frame_t)
    wall = np.asarray(wall_ms)
    cpu = np.asarray(cpu_ms)
    blocks = []
    for b0 in np.arange(frame_t.min(), frame_t.max(), BLOCK_S):
        inside = (frame_t >= b0) & (frame_t < b0 + BLOCK_S)
        if np.count_nonzero(inside) >= 20:
            blocks.append(
                {
                    "t0_s": float(b0),
                    "frames": int(np.count_nonzero(inside)),
                    "wall_p95_ms": float(np.percentile(wall[inside], 95)),
                    "cpu_p95_ms": float(np.percentile(cpu[inside], 95)),
                    "wall_p50_ms": float(np.percentile(wall[inside], 50)),
                }
            )
    # Filtered estimates: the latest answer per node (a merged second camera updates it).
    last = {}
    for t, q in zip(filtered_t, filtered_q):
        last[t] = q
    f_t = np.array(sorted(last))
    f_q = np.array([last[t] for t in f_t])
    smoothed = stream.smoothed_
    s_t = np.array([e.t for e in smoothed])
    s_q = np.array([e.q for e in smoothed])
    slope = np.polyfit([b["t0_s"] for b in blocks], [b["cpu_p95_ms"] for b in blocks], 1)[0] if len(blocks) > 1 else 0.0
    return {
        "method": method,
        "seed": seed,
        "duration_s": duration,
        "camera_frames": int(frame_t.size),
        "nodes": len(trajectory),
        "latency_wall_ms": _percentiles(wall),
        "latency_cpu_ms": _percentiles(cpu),
        "latency_blocks": blocks,
        "cpu_p95_slope_ms_per_10s": float(slope * BLOCK_S),
        "accuracy_filtered": _accuracy(f_t, f_q, session),
        "accuracy_smoothed_at_lag": _accuracy(s_t, s_q, session) if s_t.size > 10 else None,
        "accuracy_final": _accuracy(trajectory.t, trajectory.q, session),
        "smoothed_lag_s": stream.settings.smoothed_lag_s,
        "fixed_lag_s": trajectory.diagnostics.get("fixed_lag_s"),
        "stream_wall_s": stream_s,
        "total_wall_s": total_s,
        "frames_per_s": frame_t.size / stream_s,
        "real_time_factor": duration / stream_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "load_average_1min": [load_before, load_after],
        "counts": {
            k: trajectory.diagnostics[k]
            for k in ("marker_factors", "flips_resolved", "imu_factors", "imu_gaps", "frames")
        },
    }


def _summary(runs: list[dict]) -> dict:
    out = {}
    for method in METHODS:
        rs = [r for r in runs if r["method"] == method]
        if not rs:
            continue
        out[method] = {
            "seeds": [r["seed"] for r in rs],
            "wall_p95_ms_mean": float(np.mean([r["latency_wall_ms"]["p95"] for r in rs])),
            "wall_p99_ms_mean": float(np.mean([r["latency_wall_ms"]["p99"] for r in rs])),
            "cpu_p50_ms_mean": float(np.mean([r["latency_cpu_ms"]["p50"] for r in rs])),
            "cpu_p95_ms_mean": float(np.mean([r["latency_cpu_ms"]["p95"] for r in rs])),
            "cpu_p99_ms_mean": float(np.mean([r["latency_cpu_ms"]["p99"] for r in rs])),
            "cpu_p95_slope_ms_per_10s_mean": float(np.mean([r["cpu_p95_slope_ms_per_10s"] for r in rs])),
            "filtered_mean_angle_rmsd_deg": float(np.mean([r["accuracy_filtered"]["mean_angle_rmsd_deg"] for r in rs])),
            "smoothed_at_lag_mean_angle_rmsd_deg": float(
                np.mean(
                    [r["accuracy_smoothed_at_lag"]["mean_angle_rmsd_deg"] for r in rs if r["accuracy_smoothed_at_lag"]]
                )
            ),
            "final_mean_angle_rmsd_deg": float(np.mean([r["accuracy_final"]["mean_angle_rmsd_deg"] for r in rs])),
            "final_mean_translation_rmsd_cm": float(
                np.mean([r["accuracy_final"]["mean_translation_rmsd_cm"] for r in rs])
            ),
            "frames_per_s_mean": float(np.mean([r["frames_per_s"] for r in rs])),
            "peak_rss_mb_max": float(max(r["peak_rss_mb"] for r in rs)),
        }
    return out


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=RESULTS.parent
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--duration", type=float, default=60.0, help="session length (s)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--config", default=None, help="SmootherConfig TOML (default: the shared defaults)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one SmootherConfig field (TOML value), e.g. --set motion.angular_density=50.0",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_online.json")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set {item!r}: expected KEY=VALUE")
        overrides[key.strip()] = tomllib.loads(f"v = {value}")["v"]

    from gaitsam.io.atomic import atomic_write_text

    def write(complete: bool) -> None:
        doc = {
            "benchmark": "online factor-graph smoothers (isam2, fixed-lag) on simulated paper2021 sessions",
            "created": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
            "git_commit": _git_commit(),
            "config": args.config or "SmootherConfig defaults",
            "overrides": overrides,
            "duration_s": args.duration,
            "targets": {"update_p95_ms": 8.0, "update_p99_ms": 16.7, "growth": "none with trial length"},
            "notes": [
                "latency_cpu_ms is the pushing thread's CPU time per camera frame; latency_wall_ms also counts "
                "time waiting for a CPU on a shared machine (see load_average_1min).",
                "accuracy compares estimates (camera clock) with the truth shifted by the true IMU-to-camera offset.",
            ],
            "summary": _summary(runs),
            "runs": runs,
        }
        doc["complete"] = complete
        atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")

    runs = []
    context = mp.get_context("spawn")
    for seed in args.seeds:
        for method in args.methods:
            with cf.ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
                result = pool.submit(run_one, method, seed, args.duration, args.config, overrides).result()
            runs.append(result)
            lat, acc = result["latency_cpu_ms"], result["accuracy_final"]
            print(
                f"seed {seed} {method:9s} cpu p50 {lat['p50']:.2f} p95 {lat['p95']:.2f} p99 {lat['p99']:.2f} ms"
                f" | wall p95 {result['latency_wall_ms']['p95']:.2f} p99 {result['latency_wall_ms']['p99']:.2f} ms"
                f" | filtered {result['accuracy_filtered']['mean_angle_rmsd_deg']:.2f}°"
                f" final {acc['mean_angle_rmsd_deg']:.2f}° {acc['mean_translation_rmsd_cm']:.2f} cm"
                f" | load {result['load_average_1min'][1]:.1f}",
                flush=True,
            )
            write(complete=False)  # partial results survive an interrupted run
    write(complete=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
