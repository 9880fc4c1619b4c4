"""How far can honest bands' measured coverage stray from 95 % on a few seeds? (issue 16)

The calibration error is constant over a trial: for each seed and coordinate it is one draw,
``e_cal = σ_cal z`` with ``z ~ N(0, 1)``, on top of the estimator's own error, which varies over
the trial.  A band ``q ± 1.96 σ`` with ``σ² = σ_cal² + σ_est²`` is then exactly calibrated, yet on
one seed a coordinate whose ``σ_cal`` dominates is covered either nearly always or nearly never.
The measured coverage of a group (the mean over its coordinates and seeds) is therefore a
binomial-like average of a few draws, and on 2-5 seeds it falls outside 90-98 % often.

This script draws that distribution for perfectly calibrated bands: per seed and coordinate
``z``, and the estimator's error as a Gaussian AR(1) over the trial's samples (correlation
time ``--correlation-s``), with the calibration's share ``ρ = σ_cal / σ`` (``--shares``).  It
reports, per number of seeds, each group's chance of a coverage inside 90-98 % and the chance
that every group is inside at once, the groups as the project states them (pelvis 6, hip 6,
knee 2, ankle 4 coordinates; groups are independent here, which they nearly are).

Usage::

    .venv/bin/python scripts/bench_calibration_coverage_spread.py --seeds 1 2 3 5 10 20 \\
        --out scripts/results/bench_calibration_coverage_spread.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
GROUP_SIZES = {"pelvis": 6, "hip": 6, "knee": 2, "ankle": 4}
Z_95 = 1.959963984540054
LOW, HIGH = 0.90, 0.98


def group_coverage(
    rng: np.random.Generator, seeds: int, size: int, share: float, samples: int, phi: float, trials: int
) -> np.ndarray:
    """Measured coverage of one group of ``size`` coordinates over ``seeds`` seeds, ``trials`` times."""
    z = rng.standard_normal((trials, seeds, size, 1))
    n = np.empty((trials, seeds, size, samples))
    n[..., 0] = rng.standard_normal((trials, seeds, size))
    innovation = np.sqrt(1.0 - phi**2)
    for k in range(1, samples):
        n[..., k] = phi * n[..., k - 1] + innovation * rng.standard_normal((trials, seeds, size))
    error = share * z + np.sqrt(1.0 - share**2) * n  # in units of the band's σ
    return np.mean(np.abs(error) <= Z_95, axis=(1, 2, 3))


def spread(seeds: int, share: float, *, samples: int, phi: float, trials: int, seed: int) -> dict:
    rng = np.random.default_rng([seed, seeds, round(1000 * share)])
    inside = {}
    all_inside = np.ones(trials, dtype=bool)
    quantiles = {}
    for group, size in GROUP_SIZES.items():
        c = group_coverage(rng, seeds, size, share, samples, phi, trials)
        ok = (c >= LOW) & (c <= HIGH)
        inside[group] = float(ok.mean())
        quantiles[group] = np.quantile(c, [0.05, 0.5, 0.95]).tolist()
        all_inside &= ok
    return {
        "seeds": seeds,
        "calibration_share": share,
        "p_inside_90_98": inside,
        "p_every_group_inside": float(all_inside.mean()),
        "coverage_quantiles_5_50_95": quantiles,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 5, 10, 20])
    ap.add_argument("--shares", type=float, nargs="+", default=[0.5, 0.7, 0.9])
    ap.add_argument("--samples", type=int, default=300, help="samples of a trial (e.g. 59 s at 5 Hz)")
    ap.add_argument("--correlation-s", type=float, default=0.5, help="the estimator error's correlation time")
    ap.add_argument("--rate-hz", type=float, default=5.0, help="rate of the samples")
    ap.add_argument("--trials", type=int, default=4000)
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_calibration_coverage_spread.json")
    args = ap.parse_args(argv)
    cpu, wall = time.process_time(), time.perf_counter()
    phi = float(np.exp(-1.0 / (args.correlation_s * args.rate_hz)))
    rows = [
        spread(s, share, samples=args.samples, phi=phi, trials=args.trials, seed=16)
        for share in args.shares
        for s in args.seeds
    ]
    doc = {
        "script": "scripts/bench_calibration_coverage_spread.py",
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "complete": True,
        "what": "measured group coverage of exactly calibrated bands (95 %), calibration error constant per seed",
        "group_sizes": GROUP_SIZES,
        "samples": args.samples,
        "correlation_s": args.correlation_s,
        "rate_hz": args.rate_hz,
        "trials": args.trials,
        "cpu_s": time.process_time() - cpu,
        "wall_s": time.perf_counter() - wall,
        "rows": rows,
    }
    from gaitsam.io.atomic import atomic_write_text

    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    for r in rows:
        print(
            f"share {r['calibration_share']:.1f}, {r['seeds']:2d} seeds: every group inside {r['p_every_group_inside']:.3f}; "
            + ", ".join(f"{g} {p:.2f}" for g, p in r["p_inside_90_98"].items())
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
