"""Does the calibration stage's σ_cal match the estimator's own response to a calibration error? (issue 16)

The stage (:mod:`gaitsam.calibration.uncertainty`) predicts the q error a calibration error
causes by re-solving the estimate's unit poses with inverse geometry, which follows the unit
poses exactly.  The estimators do not: their motion model, joint priors and IMU factors resist
part of a constant offset.  The honest answer is the estimator itself: estimate the same trial
again with calibration errors drawn from the calibration's own covariance ``C`` and take the
spread of the estimates.

For each seed of ``paper2021`` (the calibration simulated end to end, as
``scripts/bench_calibration.py``; a shorter trial than its 60 s) and each procedure, this
script estimates the trial with the calibrated subject, then ``--samples`` times with the
subject moved by ``θ ~ N(0, C)`` (:func:`gaitsam.calibration.uncertainty.perturbed_subject`),
and compares per DoF and group, over the trial's samples:

- ``sigma_mc``: the Monte Carlo spread of the re-estimates about the nominal one (RMS over time
  of the per-sample standard deviation), the estimator's response;
- ``sigma_stage``: the stage's σ_cal on the nominal estimate (RMS over time);
- their ratio, and the nominal estimate's coverage of the truth with σ_est alone, with
  σ_est ⊕ σ_stage and with σ_est ⊕ σ_mc.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_calibration_response.py --seeds 1 2 --duration 20 --samples 12 \\
        --out scripts/results/bench_calibration_response.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_calibration import (
    SKIP_S,
    Chain,
    _jsonable_report,
    calibrated_subjects,
    close_seed,
    coverage,
    header,
    run_and_write,
)

RESULTS = Path(__file__).resolve().parent / "results"
PROCEDURES = ("paper", "best")


def _estimate(method: str, session):
    from threadpoolctl import threadpool_limits

    from gaitsam.estimators.registry import make_estimator

    with threadpool_limits(1):
        traj = make_estimator(method).estimate(session)
    return traj.t, traj.q, traj.q_std()


def response(chain: Chain, subject, method: str, samples: int, rng: np.random.Generator) -> dict:
    """The estimator's spread under sampled calibration errors against the stage's σ_cal."""
    from gaitsam.calibration.uncertainty import (
        calibration_coordinate_covariance,
        calibration_covariance,
        perturbed_subject,
    )
    from gaitsam.conventions import COORDINATE_NAMES
    from gaitsam.gait.coverage import DOF_GROUPS

    C, _ = calibration_covariance(subject)
    cpu = time.process_time()
    t, q, std = _estimate(method, chain.trial(subject))
    nominal_cpu = time.process_time() - cpu
    cov, stage = calibration_coordinate_covariance(subject, t, q)
    sigma_stage = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    L = np.linalg.cholesky(C + 1e-15 * np.eye(C.shape[0]))
    dq = []
    for _ in range(samples):
        theta = L @ rng.standard_normal(C.shape[0])
        ts, qs, _ = _estimate(method, chain.trial(perturbed_subject(subject, theta)))
        qs = np.column_stack([np.interp(t, ts, qs[:, j]) for j in range(qs.shape[1])])
        dq.append(qs - q)
    dq = np.asarray(dq)
    sigma_mc = np.sqrt(np.mean(dq**2, axis=0))  # about the nominal estimate: the stage's definition too
    keep = t >= t[0] + SKIP_S
    per_dof = {}
    for j, n in enumerate(COORDINATE_NAMES):
        a, b = float(np.sqrt(np.mean(sigma_mc[keep, j] ** 2))), float(np.sqrt(np.mean(sigma_stage[keep, j] ** 2)))
        per_dof[n] = {"sigma_mc": a, "sigma_stage": b, "ratio_mc_over_stage": a / b if b > 0 else None}
    groups = {}
    for g, names in DOF_GROUPS.items():
        r = [per_dof[n]["ratio_mc_over_stage"] for n in names if per_dof[n]["ratio_mc_over_stage"] is not None]
        groups[g] = float(np.sqrt(np.mean(np.square(r))))
    return {
        "samples": samples,
        "nominal_cpu_s": nominal_cpu,
        "per_dof": per_dof,
        "ratio_mc_over_stage_groups": groups,
        "coverage_estimator": coverage(t, q, std, chain.t_ref, chain.q_ref),
        "coverage_stage": coverage(t, q, np.sqrt(std**2 + sigma_stage**2), chain.t_ref, chain.q_ref),
        "coverage_mc": coverage(t, q, np.sqrt(std**2 + sigma_mc**2), chain.t_ref, chain.q_ref),
        "stage_cpu_s": stage["cpu_s"],
    }


def run_seed(task: dict) -> dict:
    from gaitsam.subject import Subject

    os.environ["GAITSAM_SMOOTHER_WORKERS"] = "1"
    seed = task["seed"]
    work = Path(tempfile.mkdtemp(prefix=f"bench_calibration_response_{seed}_"))
    out: dict = {"seed": seed, "load_average_1min_start": os.getloadavg()[0], "procedures": {}}
    cpu, wall = time.process_time(), time.perf_counter()
    rng = np.random.default_rng(1000 + seed)
    try:
        chain = Chain(seed, task["duration"], work)
        chain.run_cli()
        for procedure, path in calibrated_subjects(chain, task["procedures"], out):
            subject = Subject.load(path)
            r = response(chain, subject, task["method"], task["samples"], rng)
            out["procedures"][procedure] = r
            print(f"[seed {seed}] {procedure}: MC/stage {r['ratio_mc_over_stage_groups']}", flush=True)
    finally:
        close_seed(out, work, cpu, wall)
    return out


def summarise(seeds: list[dict]) -> dict:
    out: dict = {}
    for procedure in PROCEDURES:
        rs = [s["procedures"][procedure] for s in seeds if procedure in s.get("procedures", {})]
        if not rs:
            continue
        entry = {"seeds": [s["seed"] for s in seeds if procedure in s.get("procedures", {})]}
        entry["ratio_mc_over_stage_groups"] = {
            g: float(np.sqrt(np.mean([r["ratio_mc_over_stage_groups"][g] ** 2 for r in rs])))
            for g in rs[0]["ratio_mc_over_stage_groups"]
        }
        for key in ("coverage_estimator", "coverage_stage", "coverage_mc"):
            entry[key] = {g: float(np.mean([r[key]["groups"][g] for r in rs])) for g in rs[0][key]["groups"]}
        out[procedure] = entry
    return out


def write(path: Path, args, seeds: list[dict], complete: bool) -> None:
    from gaitsam.io.atomic import atomic_write_text

    doc = {
        **header("scripts/bench_calibration_response.py", args, complete),
        "method": args.method,
        "samples": args.samples,
        "summary": summarise(seeds),
        "per_seed": sorted(seeds, key=lambda s: s["seed"]),
    }
    atomic_write_text(path, json.dumps(doc, indent=1, default=_jsonable_report) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--samples", type=int, default=12)
    ap.add_argument("--method", default="batch")
    ap.add_argument("--procedures", nargs="+", default=list(PROCEDURES), choices=PROCEDURES)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_calibration_response.json")
    args = ap.parse_args(argv)
    tasks = [
        {"seed": s, "duration": args.duration, "samples": args.samples, "method": args.method,
         "procedures": args.procedures}
        for s in args.seeds
    ]  # fmt: skip
    seeds = run_and_write(tasks, args, run_seed, write)
    print(json.dumps(summarise(seeds), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
