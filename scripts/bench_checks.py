"""What the safety of issue 19 costs: the plausibility checks and C3D reading in a child process.

    nice -n 10 .venv/bin/python scripts/bench_checks.py

On a simulated paper2021 trial of 60 s (seed 1): loading the session (with the unit
checks), the checks before estimation (:func:`gaitsam.checks.check_inputs`) and
before certification (:func:`gaitsam.checks.check_outputs`, on the true trajectory).
On the real C3D files of ``../shared/data/c3d`` (when present): ezc3d in this process
against gaitsam's ``read_c3d`` (structure checks, then ezc3d in the reused child
process), the median of 5 reads each.  Writes ``scripts/results/bench_checks.json``
with the commit, the machine load and wall/CPU times.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GAITSAM_SHARED_DATA", ROOT.parent / "shared" / "data"))


def timed(action, repeats: int = 5) -> dict:
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        action()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return {"wall_s_median": float(np.median(walls)), "cpu_s_median": float(np.median(cpus)), "repeats": repeats}


def main() -> int:
    from gaitsam.checks import check_inputs, check_outputs
    from gaitsam.io.c3d import check_c3d, read_c3d
    from gaitsam.session import Session
    from gaitsam.sim.simulate import simulate_session
    from gaitsam.trajectory import Trajectory

    wall0, cpu0 = time.perf_counter(), time.process_time()
    folder = Path(tempfile.mkdtemp(prefix="bench-checks-")) / "walk"
    simulate_session("paper2021", duration=60.0, seed=1, name="walk").save(folder)
    session = Session.load(folder)
    truth = Trajectory(t=session.truth.t, q=session.truth.q, method="truth")
    report: dict = {
        "session": {"preset": "paper2021", "duration_s": 60.0, "seed": 1, "marker_rows": len(session.markers)},
        "session_load": timed(lambda: Session.load(folder), 3),
        "check_inputs": timed(lambda: check_inputs(session)),
        "check_outputs": timed(lambda: check_outputs(truth, session), 3),
        "c3d": {},
    }
    inputs = check_inputs(session)
    outputs = check_outputs(truth, session)
    report["check_inputs"]["problems"], report["check_inputs"]["warnings"] = inputs.problems, inputs.warnings
    report["check_outputs"]["problems"] = outputs.problems
    if (SHARED / "c3d").is_dir():
        import ezc3d

        read_c3d(next((SHARED / "c3d").glob("*.c3d")))  # start the child once, as a long-running process would
        for path in sorted((SHARED / "c3d").glob("*.c3d")):
            report["c3d"][path.name] = {
                "bytes": path.stat().st_size,
                "ezc3d_in_process": timed(lambda p=path: ezc3d.c3d(str(p))),
                "check_c3d": timed(lambda p=path: check_c3d(p)),
                "read_c3d_child": timed(lambda p=path: read_c3d(p)),
            }
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False)
    report["run"] = {
        "commit": commit.stdout.strip(),
        "load_average": os.getloadavg(),
        "wall_s": time.perf_counter() - wall0,
        "cpu_s": time.process_time() - cpu0,
        "cpus": os.cpu_count(),
    }
    out = ROOT / "scripts" / "results" / "bench_checks.json"
    out.write_text(json.dumps(report, indent=2) + "\n")
    for key in ("session_load", "check_inputs", "check_outputs"):
        print(f"{key}: {report[key]['wall_s_median']:.3f} s wall, {report[key]['cpu_s_median']:.3f} s CPU")
    for name, entry in report["c3d"].items():
        print(
            f"{name}: ezc3d {entry['ezc3d_in_process']['wall_s_median'] * 1e3:.0f} ms, check "
            f"{entry['check_c3d']['wall_s_median'] * 1e3:.1f} ms, read_c3d {entry['read_c3d_child']['wall_s_median'] * 1e3:.0f} ms"
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
