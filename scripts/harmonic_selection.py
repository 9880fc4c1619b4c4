"""Harmonic selection for the EKF-FS (paper Eq. 10, Fig. 5) on simulated reference trials.

Fits Fourier series with N_H = 1..10 (one common ω) to the true joint coordinates of
simulated treadmill trials and reports, per N_H, the RMSD of the angles and of the
series' analytic velocities and accelerations against the true ones (the
simulator's ``truth.sensors["v"]`` / ``["a"]`` when present, else numerical
derivatives).  Writes ``scripts/results/harmonic_selection.json`` (table per trial
and mean ± SD) and ``scripts/results/harmonic_selection.png`` (Fig. 5-style).

Usage::

    .venv/bin/python scripts/harmonic_selection.py --seeds 1 2 3 --duration 60
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bench_common import load_sim_config, provenance
from gaitsam.estimators.harmonics import harmonic_selection, plot_harmonic_selection
from gaitsam.io.atomic import atomic_write_text
from gaitsam.sim import simulate_session

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper2021")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--max-harmonics", type=int, default=10)
    ap.add_argument("--chosen", type=int, default=4, help="N_H marked on the figure (paper: 4)")
    ap.add_argument("--out", type=Path, default=RESULTS / "harmonic_selection.json")
    ap.add_argument("--figure", type=Path, default=RESULTS / "harmonic_selection.png")
    args = ap.parse_args()

    tables = []
    sim_config = load_sim_config(args.preset)
    for seed in args.seeds:
        truth = simulate_session(sim_config, duration=args.duration, seed=seed).truth
        v = truth.sensors.get("v")
        a = truth.sensors.get("a")
        if v is not None and np.shape(v) != truth.q.shape:
            v = a = None
        if a is not None and np.shape(a) != truth.q.shape:
            a = None
        table = harmonic_selection(truth.t, truth.q, v, a, harmonics=range(1, args.max_harmonics + 1))
        tables.append({"seed": seed, "derivatives": "truth" if v is not None else "numerical", "rows": table})
        print(f"seed {seed}: " + ", ".join(f"N_H={r['n_harmonics']}: {r['angle_rmsd_deg']:.2f}°" for r in table))

    summary = []
    for i, row in enumerate(tables[0]["rows"]):
        entry = {"n_harmonics": row["n_harmonics"]}
        for key in (
            "angle_rmsd_deg",
            "velocity_rmsd_deg",
            "acceleration_rmsd_deg",
            "angle_rmsd_cm",
            "velocity_rmsd_cm",
            "acceleration_rmsd_cm",
            "stride_frequency_hz",
        ):
            vals = [t["rows"][i][key] for t in tables]
            entry[key] = [float(np.mean(vals)), float(np.std(vals))]
        summary.append(entry)
    result = {
        "what": "Fourier-series fit of reference joint trajectories per number of harmonics (Eq. 10, Fig. 5)",
        "preset": args.preset,
        "seeds": args.seeds,
        "provenance": provenance(args.preset),
        "duration_s": args.duration,
        "units": "angles deg, deg/s, deg/s² (mean of the 15 angles); translations cm, cm/s, cm/s² (mean of 3)",
        "summary_mean_sd": summary,
        "trials": tables,
    }
    atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")
    plot_harmonic_selection([t["rows"] for t in tables], args.figure, chosen=args.chosen)
    print("N_H  angle(deg)  velocity(deg/s)  acceleration(deg/s²)")
    for e in summary:
        print(
            f"{e['n_harmonics']:3d}  {e['angle_rmsd_deg'][0]:9.2f}  {e['velocity_rmsd_deg'][0]:14.1f}  "
            f"{e['acceleration_rmsd_deg'][0]:18.0f}"
        )
    print(f"wrote {args.out} and {args.figure}")


if __name__ == "__main__":
    main()
