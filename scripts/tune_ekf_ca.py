"""Tune the EKF-CA's 13 parameters (paper Eq. 9) on training trials; confirm on held-out seeds.

The paper tuned on one subject's trial against stereophotogrammetry and used the result
for all subjects (Sec. II.D).  Here the training trials are several paper2021 sessions
(seeds 11–14 by default), the reference is the simulated truth on the camera clock (the
estimate's clock), the search is CMA-ES on the Dask study engine
(:class:`gaitsam.estimators.tuning.EkfCaTuner`) and stops on convergence or stagnation.
It starts from the variances the training references themselves imply
(:func:`gaitsam.estimators.tuning_start.reference_start`; ``--start v_opt``: the paper's V_opt).  The tuned filter is then run on held-out seeds (21–30 by default) beside
EKF-FS and EKF-CA with the paper's V_opt, on the same sessions.  Writes:

- ``scripts/results/ekf_ca_tuning.json``: settings, every evaluation and generation, the
  stop reason, the best vector, wall and CPU time, machine load, and the held-out
  comparison (mean angle RMSD per seed and method);
- ``scripts/results/ekf_ca_tuned.toml``: a complete EKF-CA config with the tuned vector,
  usable as ``gaitsam run --method ekf-ca --config ...``.

Usage::

    nice -n 10 .venv/bin/python scripts/tune_ekf_ca.py
    .venv/bin/python scripts/tune_ekf_ca.py --train-seeds 11 12 --duration 8 --held-out 21 22
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import tomli_w

from bench_common import load_sim_config, provenance
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCaConfig
from gaitsam.estimators.registry import make_estimator
from gaitsam.estimators.tuning import EkfCaTuner, TuningSettings
from gaitsam.estimators.tuning_start import reference_start
from gaitsam.gait.metrics import joint_errors
from gaitsam.io.atomic import atomic_write_text
from gaitsam.sim import simulate_session
from gaitsam.study import connect, evaluate_on_cluster

RESULTS = Path(__file__).resolve().parent / "results"


def held_out_trial(item: tuple) -> dict:
    """Mean angle RMSD of EKF-FS, EKF-CA (V_opt, the search's start, tuned) on one held-out seed."""
    sim_config, seed, duration, vectors, skip_s = item
    session = simulate_session(sim_config, duration=duration, seed=seed)
    out = {"seed": seed}
    variants = [("ekf-fs", "ekf-fs", {}), ("ekf-ca V_opt", "ekf-ca", {})]
    variants += [(label, "ekf-ca", overrides) for label, overrides in vectors.items()]
    for label, method, overrides in variants:
        cpu = time.process_time()
        traj = make_estimator(method, overrides=overrides).estimate(session)
        t_truth = session.truth.times_on_camera_clock()
        errors = joint_errors(traj.t, traj.q, t_truth, session.truth.q, skip_s=skip_s)
        out[label] = {
            "mean_angle_rmsd_deg": errors["mean_angle_rmsd_deg"],
            "mean_translation_rmsd_cm": errors["mean_translation_rmsd_cm"],
            "diverged": bool(traj.diagnostics["diverged"]),
            "cpu_seconds": time.process_time() - cpu,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper2021")
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[11, 12, 13, 14])
    ap.add_argument("--duration", type=float, default=10.0, help="training trial length (s)")
    ap.add_argument("--held-out", type=int, nargs="+", default=list(range(21, 31)))
    ap.add_argument("--held-out-duration", type=float, default=60.0)
    ap.add_argument(
        "--start",
        choices=("reference", "v_opt"),
        default="reference",
        help="start vector: the training references' own variances, or the paper's V_opt",
    )
    ap.add_argument("--bound-factor", type=float, default=1e3, help="bounds = start ×/÷ this")
    ap.add_argument("--initial-step", type=float, default=0.5, help="CMA-ES σ₀ in log10(V)")
    ap.add_argument(
        "--stall-generations",
        type=int,
        default=8,
        help="stop when the best cost improved by < --tol-rel-improvement over this many generations",
    )
    ap.add_argument("--tol-rel-improvement", type=float, default=0.01)
    ap.add_argument(
        "--tie-r-theta",
        action="store_true",
        help="search the six R_θ as one coordinate, at the start's ratios (8 coordinates instead of 13)",
    )
    ap.add_argument("--tol-x", type=float, default=0.05)
    ap.add_argument("--tol-rel-cost", type=float, default=1e-3)
    ap.add_argument("--max-evaluations", type=int, default=3000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler (default: local)")
    ap.add_argument("--out", type=Path, default=RESULTS / "ekf_ca_tuning.json")
    ap.add_argument("--config-out", type=Path, default=RESULTS / "ekf_ca_tuned.toml")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("distributed").setLevel(logging.WARNING)

    sim_config = load_sim_config(args.preset)
    trials = []
    for seed in args.train_seeds:
        s = simulate_session(sim_config, duration=args.duration, seed=seed)
        trials.append((s, s.truth.times_on_camera_clock(), s.truth.q))
    start = reference_start(trials) if args.start == "reference" else V_OPT.copy()
    settings = TuningSettings(
        start=start,
        lower=start / args.bound_factor,
        upper=start * args.bound_factor,
        initial_step_log10=args.initial_step,
        tol_x_log10=args.tol_x,
        tol_rel_cost=args.tol_rel_cost,
        max_evaluations=args.max_evaluations,
        stall_generations=args.stall_generations,
        tol_rel_improvement=args.tol_rel_improvement,
        tied=(V_NAMES[7:],) if args.tie_r_theta else (),
    )
    client = connect(args.scheduler, n_workers=args.workers)
    try:
        wall, cpu = time.perf_counter(), _cpu()
        tuner = EkfCaTuner(settings, base_config=EkfCaConfig(), client=client).tune(trials)
        wall, cpu = time.perf_counter() - wall, _cpu() - cpu
        print(
            f"tuning: cost {tuner.generations_[0]['best_cost']:.4g} -> {tuner.best_cost_:.4g} in "
            f"{tuner.n_evaluations_} runs, {len(tuner.generations_)} generations, {wall:.0f} s wall, "
            f"stop: {tuner.stop_reason_}",
            flush=True,
        )
        vectors = {"ekf-ca tuned": _overrides(tuner.best_vector_)}
        if args.start != "v_opt":
            vectors["ekf-ca start"] = _overrides(start)
        items = [(sim_config, seed, args.held_out_duration, vectors, 1.0) for seed in args.held_out]
        held_wall = time.perf_counter()
        held = evaluate_on_cluster(held_out_trial, items, client=client)
        held_wall = time.perf_counter() - held_wall
    finally:
        cluster = getattr(client, "cluster", None)
        client.close()
        if cluster is not None:
            cluster.close()
    summary = {}
    for label in ("ekf-fs", "ekf-ca V_opt", *vectors):
        x = np.array([h[label]["mean_angle_rmsd_deg"] for h in held])
        summary[label] = {
            "mean_angle_rmsd_deg_mean": float(x.mean()),
            "sd": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        }
    gap = np.array([h["ekf-ca tuned"]["mean_angle_rmsd_deg"] - h["ekf-fs"]["mean_angle_rmsd_deg"] for h in held])
    summary["tuned_minus_fs_deg"] = {"mean": float(gap.mean()), "max": float(gap.max())}
    if "ekf-ca start" in vectors:
        gap = np.array([h["ekf-ca start"]["mean_angle_rmsd_deg"] - h["ekf-fs"]["mean_angle_rmsd_deg"] for h in held])
        summary["start_minus_fs_deg"] = {"mean": float(gap.mean()), "max": float(gap.max())}
    result = {
        "what": "EKF-CA tuning (Mallat et al. 2021, Eq. 9) by CMA-ES in log10(V) on Dask; held-out check",
        "preset": args.preset,
        "provenance": provenance(args.preset),
        "training_seeds": args.train_seeds,
        "training_duration_s": args.duration,
        "held_out_seeds": args.held_out,
        "held_out_duration_s": args.held_out_duration,
        "settings": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(settings).items()},
        "parameter_names": list(V_NAMES),
        "start": args.start,
        "start_vector": start.tolist(),
        "V_opt_paper": V_OPT.tolist(),
        "best_vector": tuner.best_vector_.tolist(),
        "best": dict(zip(V_NAMES, tuner.best_vector_.tolist())),
        "best_cost": tuner.best_cost_,
        "first_generation_best_cost": tuner.generations_[0]["best_cost"],
        "stop_reason": tuner.stop_reason_,
        "converged": tuner.converged_,
        "n_evaluations": tuner.n_evaluations_,
        "n_early_stopped": sum(not h["complete"] for h in tuner.history_),
        "n_generations": len(tuner.generations_),
        "tuning_wall_seconds": wall,
        "tuning_cpu_seconds_main_process": cpu,
        "tuning_cpu_seconds_filter_runs": float(sum(h["cpu_seconds"] for h in tuner.history_)),
        "held_out_wall_seconds": held_wall,
        "workers": args.workers,
        "load_average_at_end": os.getloadavg(),
        "held_out_summary": summary,
        "held_out": held,
        "generations": tuner.generations_,
        "history": tuner.history_,
    }
    atomic_write_text(args.out, json.dumps(result, indent=1, default=float) + "\n")
    config = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(tuner.config_).items()}
    config = {k: v for k, v in config.items() if v is not None}
    header = (
        f"# EKF-CA tuned by scripts/tune_ekf_ca.py (Eq. 9, CMA-ES) on {args.preset} seeds {args.train_seeds}, "
        f"{args.duration:g} s each; held-out seeds {args.held_out[0]}-{args.held_out[-1]}: "
        f"{summary['ekf-ca tuned']['mean_angle_rmsd_deg_mean']:.2f} deg (EKF-FS "
        f"{summary['ekf-fs']['mean_angle_rmsd_deg_mean']:.2f} deg)\n"
    )
    atomic_write_text(args.config_out, header + tomli_w.dumps(config))
    for label, v in summary.items():
        print(label, v)
    print(f"wrote {args.out} and {args.config_out}")


def _overrides(V: np.ndarray) -> dict:
    """EKF-CA config overrides for a tuning vector V (13 values, V_NAMES order)."""
    out = dict(zip(V_NAMES[:7], V[:7].tolist()))
    out["r_theta"] = V[7:].tolist()
    return out


def _cpu() -> float:
    """CPU seconds of this process (the filter runs' own CPU time is in the history)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    return me.ru_utime + me.ru_stime


if __name__ == "__main__":
    main()
