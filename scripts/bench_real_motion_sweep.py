"""One batch-smoother setting on real and simulated motion at once: the check a default change needs.

Each candidate is a set of :func:`gaitsam.estimators.registry.make_estimator` overrides
(``--candidate LABEL KEY=VALUE ...``, repeatable; the shipped batch is always the first row);
``two_pass=true`` among them solves twice, c1 re-centred on the first solve's mean leg posture.
Every candidate runs on the same sessions:

- real motion: every walking marker trial (:func:`bench_real_motion.walking_trials`) with the
  ``paper2021`` sensors, with and without calibration errors (``paper2021`` / ``nocal``);
- simulated motion: model-driven ``paper2021`` sessions of ``--sim-duration`` s, in the same
  variants (``simulated paper2021`` / ``simulated nocal``).

Seeds: ``--seeds`` for both (tune on 1–5, confirm on 21–25).  Metric: the mean joint-angle
RMSD (deg) against each session's truth (the same-model reference on real motion), first
``--skip`` s dropped; per trial, per variant, and the mean over trials.

Writes ``scripts/results/bench_real_motion_sweep.json`` atomically (``--out``).

Usage::

    nice -n 10 .venv/bin/python scripts/bench_real_motion_sweep.py --seeds 1 2 3 4 5 \\
        --candidate c1-20deg mean_angle.sigma_deg=20
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from bench_real_motion import RESULTS, _nocal, same_model_errors, walking_trials, write_results

TWO_PASS = "two_pass"
"""A candidate key, not an override: solve, re-centre c1 on the first solve's mean leg posture
(``mean_angle.theta_m_deg``), solve again."""


def parse_candidates(items: list[list[str]] | None) -> dict[str, dict]:
    """``[[label, key=value, ...], ...]`` → ``{label: {key: value}}``, values as TOML would read them."""
    import tomllib

    out: dict[str, dict] = {"shipped": {}}
    for label, *pairs in items or []:
        overrides = {}
        for pair in pairs:
            key, _, text = pair.partition("=")
            if not text:
                raise SystemExit(f"--candidate {label}: {pair!r} is not KEY=VALUE")
            overrides[key] = tomllib.loads(f"v = {text}")["v"]
        out[label] = overrides
    return out


def run_candidates(session, candidates: dict[str, dict], skip: float) -> dict[str, dict]:
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator

    clock = session.imu_to_camera_offset or 0.0
    out = {}
    for label, overrides in candidates.items():
        overrides = dict(overrides)
        two_pass = bool(overrides.pop(TWO_PASS, False))
        with threadpool_limits(1):
            wall, cpu = time.perf_counter(), time.process_time()
            try:
                traj = make_estimator("batch", overrides={"batch.workers": 1, **overrides}).estimate(session)
                if two_pass:
                    # c1 re-centred on the first pass's mean leg posture, and solved again.
                    mean = np.rad2deg(traj.q[:, 6:].mean(axis=0))
                    second = {"batch.workers": 1, **overrides, "mean_angle.theta_m_deg": [float(x) for x in mean]}
                    traj = make_estimator("batch", overrides=second).estimate(session)
            except Exception as e:  # a candidate that fails on a session is a result
                out[label] = {"error": f"{type(e).__name__}: {e}"}
                continue
            timing = {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}
        out[label] = {
            **timing,
            "load_average_1min": os.getloadavg()[0],
            **same_model_errors(traj.t, traj.q, session, clock, skip),
        }
    return out


def summarise(runs: list[dict], candidates: dict[str, dict]) -> dict:
    summary: dict = {}
    for variant in sorted({r["variant"] for r in runs}):
        rows = [r for r in runs if r["variant"] == variant]
        per_trial = {}
        for trial in sorted({r["trial"] for r in rows}):
            per_trial[trial] = {
                label: float(
                    np.mean(
                        [
                            r["rows"][label]["mean_angle_rmsd_deg"]
                            for r in rows
                            if r["trial"] == trial and "mean_angle_rmsd_deg" in r["rows"].get(label, {})
                        ]
                        or [np.nan]
                    )
                )
                for label in candidates
            }
        summary[variant] = {
            "per_trial": per_trial,
            "mean_over_trials": {
                label: float(np.mean([per_trial[t][label] for t in per_trial])) for label in candidates
            },
            "errors": {label: sum(1 for r in rows if "error" in r["rows"].get(label, {})) for label in candidates},
        }
    return summary


def report(summary: dict) -> str:
    lines = []
    for variant, s in summary.items():
        labels = list(s["mean_over_trials"])
        lines.append(f"== {variant}")
        lines.append("trial".ljust(34) + "".join(label[:16].rjust(17) for label in labels))
        for trial, row in s["per_trial"].items():
            lines.append(trial[:33].ljust(34) + "".join(f"{row[label]:.3f}".rjust(17) for label in labels))
        lines.append("mean".ljust(34) + "".join(f"{s['mean_over_trials'][label]:.3f}".rjust(17) for label in labels))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--preset", default="paper2021")
    parser.add_argument("--skip", type=float, default=0.5)
    parser.add_argument("--candidate", nargs="+", action="append", metavar="LABEL KEY=VALUE")
    parser.add_argument("--trials", nargs="*", help="only these real trials (file names); none: no real motion")
    parser.add_argument("--variants", nargs="+", default=["paper2021", "nocal"], choices=["paper2021", "nocal"])
    parser.add_argument("--sim-duration", type=float, default=60.0, help="0: no simulated sessions")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_real_motion_sweep.json")
    args = parser.parse_args()

    from gaitsam.sim import simulate_session
    from gaitsam.sim.config import load_preset
    from gaitsam.sim.from_markers import MarkerDrivenSimulator

    candidates = parse_candidates(args.candidate)
    trials = walking_trials()
    if args.trials is not None:
        trials = [t for t in trials if Path(t["trial"]).name in args.trials]
    config = load_preset(args.preset)
    configs = {"paper2021": config, "nocal": _nocal(config)}
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    runs = []
    for seed in args.seeds:
        for trial in trials:
            for variant in args.variants:
                session = MarkerDrivenSimulator(configs[variant], seed=seed).simulate(
                    trial["trial"], static=trial["static"]
                )
                rows = run_candidates(session, candidates, args.skip)
                runs.append({"trial": Path(trial["trial"]).name, "seed": seed, "variant": variant, "rows": rows})
                print(
                    f"{runs[-1]['trial']} {variant} seed {seed}: "
                    + ", ".join(f"{k} {v.get('mean_angle_rmsd_deg', np.nan):.3f}" for k, v in rows.items())
                )
        for variant in args.variants if args.sim_duration > 0 else ():
            session = simulate_session(configs[variant], duration=args.sim_duration, seed=seed)
            rows = run_candidates(session, candidates, args.skip)
            runs.append(
                {
                    "trial": f"simulated {args.sim_duration:g} s",
                    "seed": seed,
                    "variant": f"simulated {variant}",
                    "rows": rows,
                }
            )
            print(
                f"simulated {variant} seed {seed}: "
                + ", ".join(f"{k} {v.get('mean_angle_rmsd_deg', np.nan):.3f}" for k, v in rows.items())
            )
    summary = summarise(runs, candidates)
    write_results(
        args,
        "batch-smoother candidates on real-motion and simulated paper2021 sessions, same sessions",
        summary,
        runs,
        (start_wall, start_cpu),
        candidates=candidates,
        sim_duration_s=args.sim_duration,
    )
    print(report(summary))


if __name__ == "__main__":
    main()
