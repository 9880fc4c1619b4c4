"""What an online EKF's first push costs, with the compiled kernels warmed at construction or not.

Each (method, warm-up) runs in a fresh process, so numba's kernels start unloaded (their disk
cache is warm: run any EKF once after a change of ``ekf_kernels.py``).  An 8 s paper2021 session
is simulated first (not timed); then the online filter is constructed and fed the session's
stream.  Recorded: the construction's wall and CPU time, the wall time of the push that gives
the first estimate (EKF-FS: after its warm-up window) and of the slowest push, and the load.

Writes ``scripts/results/bench_ekf_first_push.json``.

Usage::

    .venv/bin/python scripts/bench_ekf_first_push.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bench_common import provenance
from gaitsam.io.atomic import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"


def child(method: str, warm: bool) -> dict:
    from gaitsam.estimators import ekf_estimator
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.sim import simulate_session

    session = simulate_session("paper2021", duration=8.0, seed=1)
    if not warm:
        ekf_estimator.warm_kernels = lambda: None  # the construction as it was before
    est = make_estimator(method)
    wall, cpu = time.perf_counter(), time.process_time()
    online = est.online(session)
    construct = {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}
    first, slowest = None, 0.0
    for m in session.measurement_stream():
        t0 = time.perf_counter()
        out = online.push(m)
        dt = time.perf_counter() - t0
        slowest = max(slowest, dt)
        if out is not None and first is None:
            first = dt
    online.finish()
    return {"construction": construct, "first_estimate_push_wall_s": first, "slowest_push_wall_s": slowest}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=["ekf-fs", "ekf-ca"])
    ap.add_argument("--child", nargs=2, metavar=("METHOD", "WARM"), help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_ekf_first_push.json")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], args.child[1] == "1")))
        return
    rows = []
    for method in args.methods:
        for warm in (True, False):
            cmd = [sys.executable, __file__, "--child", method, "1" if warm else "0"]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=Path(__file__).parent)
            row = {"method": method, "warm_at_construction": warm, **json.loads(out.stdout.splitlines()[-1])}
            rows.append(row)
            print(json.dumps(row), flush=True)
    doc = {
        "what": "online EKF: construction and first-push cost with and without warm_kernels at construction",
        "rows": rows,
        "provenance": provenance("paper2021"),
        "load_average": os.getloadavg(),
    }
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
