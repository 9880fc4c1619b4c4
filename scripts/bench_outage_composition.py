"""What a camera outage's error is made of, and what c1's centre does to it (issue 17, outage ≤ 2×).

On simulated ``paper2021`` trials (30 s, both cameras out over [12.5, 17.5) s, as
``scripts/bench_outage.py``), the fixed-lag smoother with the stance family on:

- ``full``: both cameras throughout (the reference: the trial's own error);
- ``outage``: the outage, c1 pulling the leg joints towards the population's θ_M (the default);
- ``outage_c1_off``: the outage without c1 (``mean_angle.enabled = false``);
- ``outage_c1_subject``: the outage with c1 centred on the subject's own mean leg angles, as the
  ``full`` run estimated them over [1, 12.5) s, before the outage (what a c1 learnt while the
  cameras see would have).  gaitsam has no such option yet: this run sets the module constant
  θ_M to those means for its duration (``THETA_M`` is c1's default centre; the initial posture
  reads it too, 12 s before the outage), and puts it back;
- ``outage_c1_subject_frontal``: the same for hip adduction, hip rotation and the subtalar angle
  only (the sagittal angles keep θ_M's centre).

For every run and interval: the mean angle RMSD, each DoF's RMSD and mean error, and each unit's
position error in R0 through the model's kinematics (``bench_outage.errors``).

Usage::

    nice -n 10 python scripts/bench_outage_composition.py --seeds 1 2 3
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_outage
from bench_common import provenance
from gaitsam.conventions import COORDINATE_INDEX

RESULTS = Path(__file__).resolve().parent / "results" / "bench_outage_composition.json"
VARIANTS = ("full", "outage", "outage_c1_off", "outage_c1_subject", "outage_c1_subject_frontal")
FRONTAL = [
    COORDINATE_INDEX[f"{joint}_{side}"]
    for side in "rl"
    for joint in ("hip_adduction", "hip_rotation", "subtalar_angle")
]


def run(session, variant: str, t0: float, t1: float, scratch: Path, subject_theta: np.ndarray | None) -> tuple:
    from threadpoolctl import threadpool_limits

    import gaitsam.conventions as conventions
    from gaitsam import pipeline
    from gaitsam.estimators.registry import make_estimator

    overrides = {"stance.enabled": True}
    if variant == "outage_c1_off":
        overrides["mean_angle.enabled"] = False
    data = bench_outage.variant_session(session, "full" if variant == "full" else "outage", t0, t1, scratch)
    population = conventions.THETA_M.copy()
    try:
        if variant == "outage_c1_subject":
            conventions.THETA_M[6:] = subject_theta  # in place: the array c1 and the initial posture read
        elif variant == "outage_c1_subject_frontal":
            conventions.THETA_M[FRONTAL] = subject_theta[np.asarray(FRONTAL) - 6]
        estimator = make_estimator("fixed-lag", overrides=overrides)
        with threadpool_limits(1):
            cpu = time.process_time()
            traj = pipeline.estimate(data, estimator)
            cpu = time.process_time() - cpu
    finally:
        conventions.THETA_M[:] = population
    info = {
        "variant": variant,
        "cpu_s": cpu,
        "load_average_1min": os.getloadavg()[0],
        "trial": bench_outage.errors(traj, session),
        "outage_interval": bench_outage.errors(traj, session, t0, t1),
        "after_outage": bench_outage.errors(traj, session, t1, t1 + (t1 - t0)),
    }
    return info, traj


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--outage", type=float, default=bench_outage.OUTAGE_S)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if any(v.startswith("outage_c1_subject") for v in args.variants) and "full" not in args.variants:
        parser.error("outage_c1_subject needs the full run (its mean angles before the outage)")

    import tempfile

    from gaitsam.sim import simulate_session

    t_mid = 0.5 * args.duration
    t0, t1 = t_mid - 0.5 * args.outage, t_mid + 0.5 * args.outage
    results = []
    start = time.perf_counter()
    for seed in args.seeds:
        session = simulate_session("paper2021", duration=args.duration, seed=seed)
        subject_theta = None
        with tempfile.TemporaryDirectory() as scratch:
            for variant in [v for v in VARIANTS if v in args.variants]:
                info, traj = run(session, variant, t0, t1, Path(scratch), subject_theta)
                if variant == "full":
                    before = (traj.t >= bench_outage.SKIP_S) & (traj.t < t0)
                    subject_theta = traj.q[before, 6:].mean(axis=0)
                    info["subject_mean_leg_angles_deg"] = np.rad2deg(subject_theta).tolist()
                info["seed"] = seed
                results.append(info)
                heels = {
                    u: np.round(v["mean_xyz"], 1).tolist()
                    for u, v in info["outage_interval"]["unit_position_error_cm"].items()
                }
                print(
                    f"seed {seed} {variant:18s} trial {info['trial']['mean_angle_rmsd_deg']:.2f}°  outage "
                    f"{info['outage_interval']['mean_angle_rmsd_deg']:.2f}°  units' mean error (cm) {heels}",
                    flush=True,
                )
        write(args, results, t0, t1, start, partial=seed != args.seeds[-1])
    print(f"wrote {args.out}")
    return 0


def summary(results: list[dict]) -> dict:
    """Per variant: means over seeds, and the outage's error over the full run's trial error (the target's ratio)."""
    out = {}
    for variant in VARIANTS:
        rows = [r for r in results if r["variant"] == variant]
        if not rows:
            continue
        entry = {
            part: float(np.mean([r[part]["mean_angle_rmsd_deg"] for r in rows]))
            for part in ("trial", "outage_interval", "after_outage")
        }
        ratios = {}
        for r in rows:
            full = next((x for x in results if x["variant"] == "full" and x["seed"] == r["seed"]), None)
            if full is not None:
                ratios[r["seed"]] = r["outage_interval"]["mean_angle_rmsd_deg"] / full["trial"]["mean_angle_rmsd_deg"]
        entry["outage_over_full_trial_per_seed"] = ratios
        if ratios:
            full_trials = [x["trial"]["mean_angle_rmsd_deg"] for x in results if x["variant"] == "full"]
            entry["outage_over_full_trial"] = entry["outage_interval"] / float(np.mean(full_trials))
        out[variant] = entry
    return out


def write(args, results: list[dict], t0: float, t1: float, start: float, *, partial: bool) -> None:
    from gaitsam.io.atomic import atomic_write_text

    report = {
        "benchmark": "bench_outage_composition",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "duration_s": args.duration,
        "seeds": args.seeds,
        "outage": {"t0": t0, "t1": t1, "cameras": "both"},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average_end": os.getloadavg()},
        "wall_s": time.perf_counter() - start,
        **provenance("paper2021"),
        "partial": partial,
        "summary": summary(results),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(report, indent=1, default=float) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
