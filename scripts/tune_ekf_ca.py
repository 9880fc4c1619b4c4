"""Tune the EKF-CA's 13 parameters (paper Eq. 9) on simulated training trials.

The paper tuned on one subject's trial against stereophotogrammetry and used the
result for all subjects (Sec. II.D).  Here the training trials are paper2021
sessions with seeds *different* from the benchmark's (``scripts/bench_ekf.py``
uses 1, 2, 3), and the reference is the simulated truth.  Writes:

- ``scripts/results/ekf_ca_tuning.json``: start, bounds, every evaluation, the best
  vector, the cost reduction, the wall time and the number of filter runs;
- ``scripts/results/ekf_ca_tuned.toml``: a complete EKF-CA config with the tuned
  vector, usable as ``gaitsam run --method ekf-ca --config ...`` or
  ``bench_ekf.py --ca-config``.

Usage::

    .venv/bin/python scripts/tune_ekf_ca.py --seeds 101 --duration 20 --max-seconds 900
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import tomli_w

from bench_common import load_sim_config
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCaConfig
from gaitsam.estimators.tuning import EkfCaTuner, TuningSettings
from gaitsam.io.atomic import atomic_write_text
from gaitsam.sim import simulate_session

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper2021")
    ap.add_argument("--seeds", type=int, nargs="+", default=[101])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--bound-factor", type=float, default=1e3, help="bounds = V_opt ×/÷ this")
    ap.add_argument("--initial-step", type=float, default=1.0, help="log10 step of the first polls")
    ap.add_argument("--min-step", type=float, default=0.125)
    ap.add_argument("--max-evaluations", type=int, default=400)
    ap.add_argument("--max-seconds", type=float, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS / "ekf_ca_tuning.json")
    ap.add_argument("--config-out", type=Path, default=RESULTS / "ekf_ca_tuned.toml")
    args = ap.parse_args()

    trials = []
    sim_config = load_sim_config(args.preset)
    for seed in args.seeds:
        s = simulate_session(sim_config, duration=args.duration, seed=seed)
        trials.append((s, s.truth.t, s.truth.q))
    settings = TuningSettings(
        start=V_OPT.copy(),
        lower=V_OPT / args.bound_factor,
        upper=V_OPT * args.bound_factor,
        initial_step_log10=args.initial_step,
        min_step_log10=args.min_step,
        max_evaluations=args.max_evaluations,
        max_seconds=args.max_seconds,
    )
    wall = time.perf_counter()
    tuner = EkfCaTuner(settings, base_config=EkfCaConfig(), max_workers=args.workers).tune(trials)
    wall = time.perf_counter() - wall
    n_samples = sum(len(s.markers) for s, _, _ in trials)  # marker rows, for scale only
    complete = [h for h in tuner.history_ if h["complete"]]
    result = {
        "what": "EKF-CA tuning (Mallat et al. 2021, Eq. 9) by parallel compass search in log10(V)",
        "preset": args.preset,
        "training_seeds": args.seeds,
        "duration_s": args.duration,
        "parameter_names": list(V_NAMES),
        "start_V_opt_paper": V_OPT.tolist(),
        "lower": settings.lower.tolist(),
        "upper": settings.upper.tolist(),
        "start_cost": tuner.history_[0]["cost"],
        "best_cost": tuner.best_cost_,
        "cost_ratio": tuner.best_cost_ / tuner.history_[0]["cost"],
        "best_vector": tuner.best_vector_.tolist(),
        "best": dict(zip(V_NAMES, tuner.best_vector_.tolist())),
        "stop_reason": tuner.stop_reason_,
        "n_evaluations": tuner.n_evaluations_,
        "n_complete_evaluations": len(complete),
        "n_early_stopped": tuner.n_evaluations_ - len(complete),
        "wall_seconds": wall,
        "workers": args.workers,
        "median_seconds_per_complete_run": float(np.median([h["seconds"] for h in complete])) if complete else None,
        "median_seconds_per_early_stopped_run": float(
            np.median([h["seconds"] for h in tuner.history_ if not h["complete"]])
        )
        if tuner.n_evaluations_ > len(complete)
        else None,
        "marker_rows_in_training": int(n_samples),
        "load_average_at_end": os.getloadavg(),
        "history": tuner.history_,
    }
    atomic_write_text(args.out, json.dumps(result, indent=1, default=float) + "\n")
    config = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(tuner.config_).items()}
    config = {k: v for k, v in config.items() if v is not None}
    header = (
        f"# EKF-CA tuned by scripts/tune_ekf_ca.py (Eq. 9) on {args.preset} seeds {args.seeds}, "
        f"{args.duration:g} s; cost {result['start_cost']:.4g} -> {result['best_cost']:.4g}\n"
    )
    atomic_write_text(args.config_out, header + tomli_w.dumps(config))
    print(
        f"cost {result['start_cost']:.4g} -> {result['best_cost']:.4g} ({tuner.n_evaluations_} runs, "
        f"{result['n_early_stopped']} stopped early, {wall:.0f} s, stop: {tuner.stop_reason_})"
    )
    print("best V:", ", ".join(f"{n}={v:.4g}" for n, v in result["best"].items()))
    print(f"wrote {args.out} and {args.config_out}")


if __name__ == "__main__":
    main()
