"""Fuzz every reader of gaitsam and count what happens (issue 19): tracebacks, hangs, crashes must be 0.

    nice -n 10 .venv/bin/python scripts/fuzz_readers.py                 # 10 000 cases per reader
    .venv/bin/python scripts/fuzz_readers.py --cases 200 --readers c3d  # a quick look

Each reader runs in its own child process (``--worker``), so that a crash (a signal)
is counted instead of ending the run; inside it, hypothesis draws the cases of
``tests/fuzzing.py`` and every outcome is recorded (nothing is shrunk or
stopped at the first failure).  Then ``--estimate`` fuzzed sessions that load and
pass the input checks are estimated (EKF-FS, the method that certified 76 508°) and
written: a result is *absurd* when its mean angle RMSD against the simulated truth
exceeds 30° or an angle leaves ±360°, and *certified* when
:func:`gaitsam.results.verify_results` accepts it.  Writes
``scripts/results/fuzz_readers.json`` with the commit, the machine load and CPU/wall
time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "scripts"))


def worker(reader_name: str, cases: int, out: Path, seed: int) -> None:
    """Run ``cases`` hypothesis cases of one reader and write the counts to ``out``."""
    from hypothesis import HealthCheck, Phase, given, settings

    from fuzzing import READERS

    reader = READERS[reader_name]
    counts = {"cases": 0, "ok": 0, "error": 0, "traceback": 0, "unclear": 0, "hang": 0}
    examples: dict[str, list[str]] = {"traceback": [], "unclear": [], "hang": []}
    loaded_sessions: list = []

    @settings(
        max_examples=cases,
        deadline=None,
        database=None,
        derandomize=False,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(reader.strategy)
    def one(case):
        outcome = reader.run(case)
        counts["cases"] += 1
        counts[outcome.kind] += 1
        if outcome.kind in examples and len(examples[outcome.kind]) < 20:
            examples[outcome.kind].append(f"{outcome.detail} <- {case!r}"[:1200])
        if outcome.kind == "ok" and reader_name.startswith("session") and len(loaded_sessions) < 400:
            loaded_sessions.append(case)

    import random

    random.seed(seed)
    one()
    out.write_text(json.dumps({"counts": counts, "examples": examples, "ok_session_cases": repr(loaded_sessions)}))


def estimate_fuzzed_sessions(n: int, seed: int) -> dict:
    """Estimate up to ``n`` fuzzed sessions that load and pass the input checks; count absurd certified ones."""
    import random

    from fuzzing import READERS

    stats = {"estimated": 0, "refused_before": 0, "failed": 0, "flagged": 0, "certified": 0, "absurd_certified": 0}
    absurd_examples: list[str] = []
    random.seed(seed)
    for name in ("session_csv", "session_toml"):
        estimate_cases(READERS[name], n // 2 if name == "session_csv" else n, stats, absurd_examples)
    stats["absurd_examples"] = absurd_examples[:10]
    return stats


def estimate_cases(reader, n: int, stats: dict, absurd_examples: list[str]) -> None:
    """Estimate the fuzzed sessions of one reader until ``stats["estimated"]`` reaches ``n``."""
    import shutil
    import tempfile

    import numpy as np
    from hypothesis import HealthCheck, Phase, given, settings

    from gaitsam.checks import InputCheckError
    from gaitsam.pipeline import run_session
    from gaitsam.results import RunResults, verify_results

    @settings(
        max_examples=40 * n,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(reader.strategy)
    def one(case):
        if stats["estimated"] >= n or reader.run(case).kind != "ok":
            return
        folder = Path(tempfile.mkdtemp(prefix="fuzz-est-"))
        try:
            reader.read(case, folder)  # the case's session folder again (run() removed its own)
            out = folder / "res"
            try:
                run_session(folder / "walk", "ekf-fs", out)
            except InputCheckError:
                stats["refused_before"] += 1
                return
            except Exception:  # a clear refusal of another kind: nothing certified
                stats["failed"] += 1
                return
            stats["estimated"] += 1
            res = RunResults.load(out)
            q = res.trajectory.q
            rmsd = (res.metrics or {}).get("joint_errors", {}).get("mean_angle_rmsd_deg", float("nan"))
            absurd = not np.isfinite(q).all() or np.degrees(np.abs(q[:, 6:])).max() > 360 or not rmsd < 30
            certified = verify_results(out) is None
            stats["certified" if certified else "flagged"] += 1
            if absurd and certified:
                stats["absurd_certified"] += 1
                absurd_examples.append(f"rmsd {rmsd} <- {case!r}"[:800])
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    one()


def estimate_issue_cases(methods: tuple[str, ...] = ("ekf-fs", "batch")) -> dict:
    """The issue's absurd results, with the input checks out of the way: are the output checks enough?

    The sample's markers in millimetres, accelerations in milli-g and scalar-last
    quaternions gave 76 508°, 969° and 243° certified; here each is estimated in memory
    (never through Session.load, which refuses them) and written with gaitsam.pipeline.write.
    """
    import dataclasses
    import tempfile

    import numpy as np

    from gaitsam.estimators.registry import make_estimator
    from gaitsam.pipeline import write
    from gaitsam.results import RunResults, verify_results
    from gaitsam.session import Session

    sample = Session.load(ROOT / "data" / "sample" / "walk")
    cases = {
        "markers_in_millimetres": lambda s: setattr(
            s, "markers", dataclasses.replace(s.markers, position=s.markers.position * 1000.0,
                                              alt_position=s.markers.alt_position * 1000.0)
        ),
        "acc_in_milli_g": lambda s: setattr(
            s, "imu", {u: dataclasses.replace(x, acc=x.acc * 1000.0 / 9.81) for u, x in s.imu.items()}
        ),
        "quaternions_scalar_last": lambda s: setattr(
            s, "markers", dataclasses.replace(s.markers, quaternion=s.markers.quaternion[:, [1, 2, 3, 0]])
        ),
    }  # fmt: skip
    out: dict = {}
    for name, edit in cases.items():
        for method in methods:
            session = dataclasses.replace(sample)
            edit(session)
            key = f"{name}/{method}"
            try:
                overrides = {"batch.compute_covariance": False} if method.startswith("batch") else None
                trajectory = make_estimator(method, None, overrides).estimate(session)
            except Exception as e:  # the estimator gave up: nothing certified
                out[key] = {"estimated": False, "error": f"{type(e).__name__}: {e}"[:300]}
                continue
            folder = Path(tempfile.mkdtemp(prefix="fuzz-issue-")) / "res"
            write(folder, trajectory, session, method=method)
            res = RunResults.load(folder)
            q = np.degrees(np.abs(res.trajectory.q[:, 6:]))
            rmsd = (res.metrics or {}).get("joint_errors", {}).get("mean_angle_rmsd_deg")
            absurd = not (rmsd is not None and rmsd < 30 and np.isfinite(q).all() and q.max() <= 360)
            out[key] = {
                "estimated": True,
                "max_angle_deg": float(np.nanmax(q)) if np.isfinite(q).any() else None,
                "mean_angle_rmsd_deg": rmsd,
                "absurd": bool(absurd),
                "certified": verify_results(folder) is None,
                "flags": res.flagged[:3],
            }
            print(f"  {key}: max |angle| {out[key]['max_angle_deg']}, RMSD {rmsd}, certified {out[key]['certified']}")
    out["absurd_certified"] = sum(1 for v in out.values() if isinstance(v, dict) and v.get("absurd") and v["certified"])
    return out


def run_metadata(wall0: float, cpu0: float) -> dict:
    """Commit, machine load and the run's wall and CPU time (this process; the workers add their own)."""
    import platform

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False)
    dirty = subprocess.run(["git", "status", "--short"], cwd=ROOT, capture_output=True, text=True, check=False)
    return {
        "commit": commit.stdout.strip(),
        "dirty": bool(dirty.stdout.strip()),
        "load_average": os.getloadavg(),
        "wall_s": time.perf_counter() - wall0,
        "cpu_s_driver": time.process_time() - cpu0,
        "cpu_s_children": sum(os.times()[2:4]),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=10_000, help="cases per reader (default 10 000)")
    parser.add_argument("--readers", nargs="+", default=None, help="readers to fuzz (default: all)")
    parser.add_argument("--estimate", type=int, default=40, help="fuzzed sessions to estimate (default 40)")
    parser.add_argument("--seed", type=int, default=19)
    parser.add_argument("--no-issue-cases", action="store_true", help="skip estimating the issue's absurd inputs")
    parser.add_argument("--out", type=Path, default=ROOT / "scripts" / "results" / "fuzz_readers.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.cases, args.worker_out, args.seed)
        return 0

    from fuzzing import READERS

    names = args.readers or list(READERS)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    report: dict = {"readers": {}, "config": {"cases_per_reader": args.cases, "seed": args.seed}}
    for name in names:
        out = args.out.with_name(f".fuzz_{name}.json")
        start = time.perf_counter()
        child = subprocess.run(
            [sys.executable, __file__, "--worker", name, "--cases", str(args.cases), "--worker-out", str(out),
             "--seed", str(args.seed)],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        entry: dict = {"wall_s": time.perf_counter() - start, "returncode": child.returncode}
        if child.returncode == 0 and out.is_file():
            doc = json.loads(out.read_text())
            entry.update(doc["counts"])
            entry["examples"] = doc["examples"]
            entry["crashes"] = 0
            out.unlink()
        else:
            entry["crashes"] = 1
            entry["stderr_tail"] = child.stderr[-2000:]
        report["readers"][name] = entry
        print(f"{name}: {entry.get('cases', 0)} cases, {entry.get('ok', 0)} ok, {entry.get('error', 0)} clear errors, "
              f"{entry.get('traceback', 0)} tracebacks, {entry.get('unclear', 0)} unclear, {entry.get('hang', 0)} hangs, "
              f"{entry['crashes']} crashes ({entry['wall_s']:.0f} s)", flush=True)  # fmt: skip
    if args.estimate:
        report["estimation"] = estimate_fuzzed_sessions(args.estimate, args.seed)
        print(f"estimation: {json.dumps({k: v for k, v in report['estimation'].items() if k != 'absurd_examples'})}")
    if not args.no_issue_cases:
        print("the issue's absurd results, input checks bypassed:")
        report["issue_cases_without_input_checks"] = estimate_issue_cases()
    totals = {
        k: sum(r.get(k, 0) for r in report["readers"].values()) for k in ("traceback", "unclear", "hang", "crashes")
    }
    totals["absurd_certified"] = report.get("estimation", {}).get("absurd_certified", 0) + report.get(
        "issue_cases_without_input_checks", {}
    ).get("absurd_certified", 0)
    totals["min_cases_per_reader"] = min(r.get("cases", 0) for r in report["readers"].values())
    report["totals"] = totals
    report["run"] = run_metadata(wall0, cpu0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"totals: {totals}\nwrote {args.out}")
    return 0 if not any(totals[k] for k in ("traceback", "unclear", "hang", "crashes", "absurd_certified")) else 1


if __name__ == "__main__":
    sys.exit(main())
