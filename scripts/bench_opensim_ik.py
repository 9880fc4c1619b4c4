"""OpenSim's inverse kinematics (``opensim-ik``) beside the smoothers and the EKFs, on the same sessions.

On simulated ``paper2021`` sessions (default 60 s, seeds 1–5) every method runs on the
same session, each in its own process (as ``bench_smoother.py`` does): the batch
smoother, the fixed-lag smoother (online, fed one measurement at a time), EKF-FS,
EKF-CA, and OpenSim 4.6's IK on the bracelet markers with and without the units'
orientations as targets.  Accuracy against the truth (first second skipped), wall and
CPU time, machine load.

Writes ``scripts/results/bench_opensim_ik.json`` (rewritten after every run, marked
incomplete until the end).  Needs the ``opensim`` extra.

    nice -n 10 .venv/bin/python scripts/bench_opensim_ik.py --seeds 1 2 3 4 5 --duration 60
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as dt
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_common import provenance  # noqa: E402
from bench_smoother import _errors, run_offline, run_online  # noqa: E402

RESULTS = HERE / "results"
OPENSIM_VARIANTS = {
    "opensim-ik": {},
    "opensim-ik (positions only)": {"use_orientations": False},
}
OFFLINE = ("batch", "ekf-fs", "ekf-ca")
ONLINE = ("fixed-lag",)


def run_opensim(folder: str, label: str, overrides: dict, seed: int) -> dict:
    """OpenSim IK on one session in this (child) process."""
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.session import Session

    session = Session.load(folder)
    estimator = make_estimator("opensim-ik", None, overrides)
    start, cpu = time.perf_counter(), time.process_time()
    traj = estimator.estimate(session)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {
        "method": label,
        "variant": "nominal",
        "seed": seed,
        "overrides": overrides,
        "wall_s": wall,
        "cpu_s": cpu,
        "load_average_1min": os.getloadavg()[0],
        "real_time_factor": float(session.truth.t[-1]) / wall,
        "mean_marker_error_rms_mm": 1e3 * traj.diagnostics["mean_marker_error_rms_m"],
        "accuracy": _errors(traj, session),
    }


def summary(results: list[dict]) -> dict:
    out = {}
    for method in sorted({r["method"] for r in results if "accuracy" in r}):
        rows = [r for r in results if r["method"] == method and "accuracy" in r]
        angle = np.array([r["accuracy"]["mean_angle_rmsd_deg"] for r in rows])
        transl = np.array([r["accuracy"]["mean_translation_rmsd_cm"] for r in rows])
        out[method] = {
            "seeds": [r["seed"] for r in rows],
            "mean_angle_rmsd_deg": float(angle.mean()),
            "angle_rmsd_range_deg": [float(angle.min()), float(angle.max())],
            "mean_translation_rmsd_cm": float(transl.mean()),
            "mean_wall_s": float(np.mean([r["wall_s"] for r in rows])),
            "mean_cpu_s": float(np.mean([r.get("cpu_s", np.nan) for r in rows])),
            "per_dof_rmsd": {
                dof: float(np.mean([r["accuracy"]["per_dof_rmsd"][dof] for r in rows]))
                for dof in rows[0]["accuracy"]["per_dof_rmsd"]
            },
        }
    return out


def write(path: Path, args, results: list[dict], complete: bool) -> dict:
    from gaitsam.io.atomic import atomic_write_text

    doc = {
        "script": "scripts/bench_opensim_ik.py",
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "complete": complete,
        "preset": "paper2021",
        "seeds": args.seeds,
        "duration_s": args.duration,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "provenance": provenance("paper2021"),
        "summary": summary(results),
        "runs": results,
    }
    atomic_write_text(path, json.dumps(doc, indent=2, default=float) + "\n")
    return doc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_opensim_ik.json")
    args = parser.parse_args(argv)

    from gaitsam.progress import Progress
    from gaitsam.sim.simulate import simulate_session

    results: list[dict] = []
    ctx = mp.get_context("spawn")
    jobs_per_seed = len(OFFLINE) + len(ONLINE) + len(OPENSIM_VARIANTS)
    progress = Progress("runs", total=jobs_per_seed * len(args.seeds), interval_s=0.0)
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            folder = str(Path(tmp) / f"seed{seed}")
            simulate_session("paper2021", duration=args.duration, seed=seed).save(folder)
            jobs = [(run_offline, (folder, m, "nominal", seed)) for m in OFFLINE]
            jobs += [(run_online, (folder, m, seed)) for m in ONLINE]
            jobs += [(run_opensim, (folder, label, o, seed)) for label, o in OPENSIM_VARIANTS.items()]
            for fn, job_args in jobs:
                with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    try:
                        r = pool.submit(fn, *job_args).result()
                    except Exception as e:  # one failing method must not hide the others' numbers
                        r = {"method": job_args[1], "seed": seed, "error": f"{type(e).__name__}: {e}"}
                results.append(r)
                acc = r.get("accuracy", {}).get("mean_angle_rmsd_deg")
                detail = f"seed {seed} {r['method']}: " + (
                    f"{acc:.2f} deg, {r['accuracy']['mean_translation_rmsd_cm']:.2f} cm, {r['wall_s']:.1f} s"
                    if acc is not None
                    else r.get("error", "")
                )
                progress.advance(detail=detail)
                write(args.out, args, results, complete=False)
    progress.close()
    doc = write(args.out, args, results, complete=True)
    print(json.dumps(doc["summary"], indent=2, default=float))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
