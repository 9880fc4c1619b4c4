"""Benchmark the paper's EKF-CA and EKF-FS on simulated paper2021 sessions.

For each seed, simulate a treadmill trial (``gaitsam.sim.simulate_session``), run
each filter, and compare its joint angles with the simulated truth
(``gaitsam.gait.metrics.joint_errors``, first second skipped).  Writes one JSON with:

- per trial and method: per-DoF RMSD (deg, cm) and Pearson CC, the rows of the
  paper's Table I (``paper_table_rows``: legs averaged over left and right), the
  tracking residuals of p, q, a and Ω (paper Fig. 6), step time (median, p95) and
  real-time factor (trial duration / filter wall time);
- per method: mean ± SD over the trials of each Table I row, next to the paper's
  headline numbers (Mallat et al., IEEE TNSRE 2021, Table I).

Usage::

    .venv/bin/python scripts/bench_ekf.py --seeds 1 2 3 --duration 60
    .venv/bin/python scripts/bench_ekf.py --ca-tuned scripts/results/ekf_ca_tuned.toml
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from bench_common import load_sim_config, provenance
from gaitsam.estimators.registry import make_estimator
from gaitsam.gait.metrics import joint_errors, paper_table_rows
from gaitsam.io.atomic import atomic_write_text
from gaitsam.sim import simulate_session

RESULTS = Path(__file__).resolve().parent / "results"


PAPER_HEADLINE = {
    "ekf-ca": {
        "mean_angle_rmsd_deg": 3.5,
        "mean_angle_cc": 0.71,
        "mean_translation_rmsd_cm": 0.6,
        "knee_rmsd_deg": 5.1,
    },
    "ekf-fs": {
        "mean_angle_rmsd_deg": 3.5,
        "mean_angle_cc": 0.69,
        "mean_translation_rmsd_cm": 0.7,
        "knee_rmsd_deg": 4.8,
    },
}
"""Mallat et al. 2021, Sec. III and Table I (10 subjects, real data against stereophotogrammetry)."""

SKIP_S = 1.0


def run_trial(preset, seed: int, duration: float, methods: list[str], configs: dict, variants: dict) -> dict:
    session = simulate_session(preset, duration=duration, seed=seed)
    out: dict = {"seed": seed, "preset": getattr(preset, "name", str(preset)), "duration_s": duration, "methods": {}}
    for label, (method, overrides, config_path) in variants.items():
        if method not in methods:
            continue
        est = make_estimator(method, config_path or configs.get(method), overrides)
        wall, cpu = time.perf_counter(), time.process_time()
        traj = est.estimate(session)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        d = traj.diagnostics
        errors = joint_errors(traj.t, traj.q, session.truth.t, session.truth.q, skip_s=SKIP_S)
        out["methods"][label] = {
            "method": method,
            "overrides": overrides,
            "config": str(config_path or configs.get(method) or "defaults (paper)"),
            "tuning_vector": est.config.vector().tolist() if hasattr(est.config, "vector") else None,
            "errors": errors,
            "table_i": paper_table_rows(errors),
            "tracking_residuals_rms": {k[: -len("_rms")]: v for k, v in d.items() if k.endswith("_rms")},
            "step_time_median_ms": d["step_time_median_ms"],
            "step_time_p95_ms": d["step_time_p95_ms"],
            "n_steps": d["n_steps"],
            "state_dimension": d["state_dimension"],
            "stepping": d["stepping"],
            "filter_seconds": d["filter_seconds"],
            "wall_seconds": wall,
            "real_time_factor": duration / wall,
            "cpu_seconds": cpu,
            "real_time_factor_cpu": duration / cpu,
            "diverged": bool(d["diverged"]),
            "gated_rows": d.get("gated_rows", 0),
        }
    return out


def summarise(trials: list[dict]) -> dict:
    labels = sorted({lab for t in trials for lab in t["methods"]})
    summary = {}
    for lab in labels:
        runs = [t["methods"][lab] for t in trials if lab in t["methods"]]
        rows = {}
        for r in runs:
            for row in r["table_i"]:
                key = f"{row['group']}:{row['label']}"
                rows.setdefault(key, {"unit": row["unit"], "rmsd": [], "cc": []})
                rows[key]["rmsd"].append(row["rmsd"])
                rows[key]["cc"].append(row["cc"])
        table = [
            {
                "row": key,
                "unit": v["unit"],
                "rmsd_mean": float(np.mean(v["rmsd"])),
                "rmsd_sd": float(np.std(v["rmsd"])),
                "cc_mean": float(np.nanmean(v["cc"])),
                "cc_sd": float(np.nanstd(v["cc"])),
            }
            for key, v in rows.items()
        ]
        method = runs[0]["method"]
        mean_angle = [r["errors"]["mean_angle_rmsd_deg"] for r in runs]
        knee = [0.5 * (r["errors"]["knee_angle_r"]["rmsd"] + r["errors"]["knee_angle_l"]["rmsd"]) for r in runs]
        summary[lab] = {
            "method": method,
            "n_trials": len(runs),
            "table_i": table,
            "mean_angle_rmsd_deg": [float(np.mean(mean_angle)), float(np.std(mean_angle))],
            "mean_angle_cc": float(np.nanmean([r["errors"]["mean_angle_cc"] for r in runs])),
            "mean_translation_rmsd_cm": float(np.mean([r["errors"]["mean_translation_rmsd_cm"] for r in runs])),
            "knee_rmsd_deg": float(np.mean(knee)),
            "step_time_median_ms": float(np.median([r["step_time_median_ms"] for r in runs])),
            "step_time_p95_ms": float(np.median([r["step_time_p95_ms"] for r in runs])),
            "real_time_factor": float(np.median([r["real_time_factor"] for r in runs])),
            "wall_seconds_per_trial": float(np.median([r["wall_seconds"] for r in runs])),
            "cpu_seconds_per_trial": float(np.median([r["cpu_seconds"] for r in runs])),
            "real_time_factor_cpu": float(np.median([r["real_time_factor_cpu"] for r in runs])),
            "diverged_trials": int(sum(r["diverged"] for r in runs)),
            "paper": PAPER_HEADLINE.get(method),
        }
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper2021")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--methods", nargs="+", default=["ekf-ca", "ekf-fs"])
    ap.add_argument("--ca-config", type=Path, default=None, help="TOML for EKF-CA (e.g. the tuned one)")
    ap.add_argument("--fs-config", type=Path, default=None, help="TOML for EKF-FS")
    ap.add_argument("--ca-tuned", type=Path, default=None, help="also run EKF-CA with this (tuned) TOML")
    ap.add_argument("--strict-paper", action="store_true", help="also run without our extensions (no flip resolution)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_ekf.json")
    args = ap.parse_args()

    configs = {"ekf-ca": args.ca_config, "ekf-fs": args.fs_config}
    variants = {m: (m, {}, None) for m in args.methods}
    if args.strict_paper:
        variants.update({f"{m}-strict-paper": (m, {"resolve_flips": False}, None) for m in args.methods})
    if args.ca_tuned is not None and "ekf-ca" in args.methods:
        variants["ekf-ca-tuned"] = ("ekf-ca", {}, args.ca_tuned)
    wall = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        sim_config = load_sim_config(args.preset)
        futures = [
            pool.submit(run_trial, sim_config, seed, args.duration, args.methods, configs, variants)
            for seed in args.seeds
        ]
        trials = [f.result() for f in futures]
    result = {
        "what": "EKF-CA / EKF-FS (Mallat et al. 2021) on simulated sessions against the simulated truth",
        "preset": args.preset,
        "seeds": args.seeds,
        "provenance": provenance(args.preset),
        "duration_s": args.duration,
        "skip_s": SKIP_S,
        "configs": {k: str(v) if v else "defaults (paper)" for k, v in configs.items()},
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "jobs": args.jobs,
            "load_average_at_end": os.getloadavg(),
            "note": "shared 2-core machine: other jobs inflate wall times; CPU-time figures are fairer",
        },
        "total_wall_seconds": time.perf_counter() - wall,
        "summary": summarise(trials),
        "trials": trials,
    }
    atomic_write_text(args.out, json.dumps(result, indent=1, default=float) + "\n")
    for lab, s in result["summary"].items():
        print(
            f"{lab:22s} mean angle RMSD {s['mean_angle_rmsd_deg'][0]:.2f} ± {s['mean_angle_rmsd_deg'][1]:.2f} deg "
            f"(paper {s['paper']['mean_angle_rmsd_deg'] if s['paper'] else '-'}), CC {s['mean_angle_cc']:.2f}, "
            f"translations {s['mean_translation_rmsd_cm']:.2f} cm, knee {s['knee_rmsd_deg']:.1f} deg, "
            f"step {s['step_time_median_ms']:.2f} ms, {s['real_time_factor']:.1f}x real time "
            f"({s['real_time_factor_cpu']:.1f}x on CPU time; {s['wall_seconds_per_trial']:.0f} s wall per trial)"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
