"""How many other subjects a leave-one-subject-out GDI basis needs, measured on real controls.

The shipped Fukuchi 2018 control strides (``data/gdi/fukuchi2018_controls_gdi9_strides.csv``:
42 healthy adults, 2 strides each) are healthy by definition, so a held-out subject scored
against a basis of ``k`` others should score as the controls do, 100 ± 10 (Schwartz &
Rozumalski's scale).  For each ``k``, ``--draws`` random folds of ``k + 1`` distinct subjects
give the held-out subject's mean GDI; its mean and SD over the draws say from how many
subjects the basis stops biasing and widening the held-out GDI.  This sets
:data:`gaitsam.study.protocol.PAPER_LOSO_OTHER_SUBJECTS` (the warning) and
:data:`~gaitsam.study.protocol.MIN_LOSO_OTHER_SUBJECTS` (the refusal).

Writes ``scripts/results/bench_loso_basis_size.json``.

Usage::

    .venv/bin/python scripts/bench_loso_basis_size.py
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from bench_common import provenance
from gaitsam.gait.gdi import N_FEATURES, basis_from_gait_matrix, gait_matrix
from gaitsam.gait.stride_table import read_stride_table
from gaitsam.io.atomic import atomic_write_text
from gaitsam.resources import data_path

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--others", type=int, nargs="+", default=[2, 3, 4, 5, 6, 9, 15, 25, 41])
    ap.add_argument("--draws", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_loso_basis_size.json")
    args = ap.parse_args()
    source = data_path("gdi/fukuchi2018_controls_gdi9_strides.csv")
    strides = read_stride_table(source)
    subject = np.array([k.session for k in strides])
    G = gait_matrix(strides)
    subjects = np.unique(subject)
    rng = np.random.default_rng(args.seed)
    wall, cpu = time.perf_counter(), time.process_time()
    rows = []
    for k in args.others:
        held = []
        for _ in range(args.draws):
            pick = rng.choice(subjects, k + 1, replace=False)
            test, train = subject == pick[0], np.isin(subject, pick[1:])
            # Fewer strides than features: keep what the SVD can give (rank - 1).
            basis = basis_from_gait_matrix(G[train], n_features=min(N_FEATURES, int(train.sum()) - 1))
            gdi = 100.0 - 10.0 * (basis.ln_distance(G[test]) - basis.ln_distance_mean) / basis.ln_distance_sd
            held.append(float(np.mean(gdi)))
        h = np.array(held)
        rows.append(
            {
                "other_subjects": k,
                "basis_strides": 2 * k,
                "held_out_gdi_mean": float(h.mean()),
                "held_out_gdi_sd": float(h.std(ddof=1)),
                "held_out_gdi_p05": float(np.percentile(h, 5)),
                "held_out_gdi_p95": float(np.percentile(h, 95)),
            }
        )
        print(f"{k:3d} others: held-out GDI {h.mean():6.1f} ± {h.std(ddof=1):4.1f}", flush=True)
    doc = {
        "what": "GDI of a held-out healthy control against a basis of k other healthy controls (real strides)",
        "source": str(source.relative_to(source.parents[2])),
        "n_subjects": int(subjects.size),
        "draws": args.draws,
        "seed": args.seed,
        "rows": rows,
        "provenance": provenance("paper2021"),
        "cpu_seconds": time.process_time() - cpu,
        "wall_seconds": time.perf_counter() - wall,
        "load_average": os.getloadavg(),
    }
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
