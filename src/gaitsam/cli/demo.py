"""``gaitsam demo``: the whole pipeline on the embedded sample, offline, in under two minutes.

    gaitsam demo

1. loads the sample session shipped in ``data/sample/`` (or, in an installation
   without it, simulates the same kind of session once into a cache folder);
2. runs the batch smoother, iSAM2, EKF-CA and EKF-FS (those installed) on a Dask
   ``LocalCluster``, as a one-session study, so a second run reuses the results;
3. computes gait events, strides, GDI and GPS from each estimate and compares them
   with the truth;
4. writes the results folders, Tables I–III and one self-contained HTML report,
   and prints where they are.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

DEMO_METHODS: tuple[str, ...] = ("batch", "isam2", "ekf-ca", "ekf-fs")
SAMPLE_FOLDER = "sample"
FALLBACK_PRESET = "paper2021"
FALLBACK_DURATION_S = 10.0
FALLBACK_SEED = 1


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run every estimator on the embedded sample and write an HTML report (no arguments needed)",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("gaitsam-demo"), help="output folder (default ./gaitsam-demo)")
    p.add_argument(
        "--methods", nargs="+", default=list(DEMO_METHODS), help=f"estimators to run (default {' '.join(DEMO_METHODS)})"
    )
    p.add_argument("--workers", type=int, default=None, help="Dask workers (default: one per core)")
    p.add_argument("--fresh", action="store_true", help="rerun every method even when its results are complete")
    p.set_defaults(func=main)


def find_sample() -> Path | None:
    """The sample session folder shipped in ``data/sample/`` (itself a session, or its first session)."""
    from gaitsam.resources import data_dirs

    for data in data_dirs():
        root = data / SAMPLE_FOLDER
        if (root / "session.toml").is_file():
            return root
        if root.is_dir():
            for child in sorted(root.iterdir()):
                if (child / "session.toml").is_file():
                    return child
    return None


def cache_folder() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gaitsam"


def sample_session(say=print) -> Path:
    """The sample session folder, simulating it into the cache when the checkout has none."""
    sample = find_sample()
    if sample is not None:
        return sample
    folder = cache_folder() / f"sample_{FALLBACK_PRESET}_{int(FALLBACK_DURATION_S)}s_s{FALLBACK_SEED}"
    if (folder / "session.toml").is_file():
        return folder
    from gaitsam.sim.simulate import simulate_session

    say(f"no data/sample in this installation: simulating a {FALLBACK_DURATION_S:.0f} s sample into {folder}")
    session = simulate_session(FALLBACK_PRESET, duration=FALLBACK_DURATION_S, seed=FALLBACK_SEED, name="sample")
    session.save(folder)
    return folder


def main(args: argparse.Namespace) -> int:
    from gaitsam.cli import CliError
    from gaitsam.estimators.registry import ESTIMATORS, available_methods
    from gaitsam.progress import Progress, stage
    from gaitsam.results import RunResults
    from gaitsam.session import Session
    from gaitsam.study.runner import run_study
    from gaitsam.study.spec import MethodSpec, StudySpec

    start = time.perf_counter()
    unknown = [m for m in args.methods if m not in ESTIMATORS]
    if unknown:
        raise CliError(f"--methods: unknown {unknown}; choose from {sorted(ESTIMATORS)}")
    installed = set(available_methods())
    methods = [m for m in args.methods if m in installed]
    missing = [m for m in args.methods if m not in installed]
    if not methods:
        raise CliError(f"none of {args.methods} is installed in this version")

    from gaitsam.study.runner import study_output_problem

    problem = study_output_problem(args.out)
    if problem is not None:  # before any work: the demo writes only into its own output folder
        raise CliError(f"--out {problem}; choose another folder (the demo's output is a study output)")
    print("gaitsam demo: the whole pipeline on the embedded sample session", flush=True)
    folder = sample_session(say=lambda m: print("  " + m, flush=True))
    session = Session.load(folder)
    summary = session.summary()
    print(
        f"  session {session.name or folder.name}: {folder}\n"
        f"  {summary['camera_frames']} camera frames, units {', '.join(session.unit_names)}, "
        f"truth {'yes' if session.truth is not None else 'no'}",
        flush=True,
    )
    if missing:
        print(f"  not installed, skipped: {', '.join(missing)}", flush=True)

    out = args.out.resolve()
    spec = StudySpec(
        name="gaitsam demo",
        output=out,
        methods=[MethodSpec(name=m, label=m) for m in methods],
        sessions=[folder],
        metrics=("joints", "strides", "gdi"),
        skip_s=0.5,
    )
    # Plain lines when the output is a log, one redrawn line on a terminal.
    bar = Progress("  estimating (methods)", total=len(methods), stream=sys.stdout)
    running: list[str] = []

    def progress(result, outcome) -> None:
        method = result["pair"].split("/")[-1]
        if method in running:
            running.remove(method)
        bar.write(f"  {method}: {result['status']}")
        bar.advance(detail="running " + ", ".join(running) if running else "")

    def say(message: str) -> None:
        if message.startswith("started: "):
            running.append(message.split("/")[-1])
            bar.detail = "running " + ", ".join(running)
            bar.refresh()
        elif not message.startswith(("done:", "failed:")):
            bar.write("  " + message)

    # Refresh every second so that the elapsed time moves while methods run.
    ticking = threading.Event()

    def tick() -> None:
        while not ticking.wait(1.0):
            bar.refresh()

    ticker = threading.Thread(target=tick, daemon=True)
    ticker.start()
    try:
        outcome = run_study(spec, n_workers=args.workers, on_pair_done=progress, progress=say, fresh=args.fresh)
    finally:
        ticking.set()
        ticker.join()
    bar.advance(len(outcome.skipped), detail=f"{len(outcome.skipped)} reused" if outcome.skipped else "")
    bar.close()
    for key in outcome.failed:
        print(f"  FAILED {key}: {outcome.errors[key]}", flush=True)
    for key, reasons in outcome.flagged.items():
        print(f"  FLAGGED {key} (written, not certified): {reasons[0]}", flush=True)

    estimated = time.perf_counter()
    print(f"  estimation and gait analysis: {estimated - start:.0f} s", flush=True)
    from gaitsam.report.html import run_report

    results = {}
    for m in methods:
        path = out / "results" / folder.name / m
        if (path / "COMPLETE").is_file():
            results[m] = RunResults.load(path)
    if not results:
        raise CliError("no method produced results; see the errors above")
    with stage("  writing the report (figures, 3D animation)"):
        report = run_report(results, session, out / "report.html", title=f"gaitsam demo: {session.name or folder.name}")

    print()
    print(f"{'method':<10} {'angle RMSD':>11} {'CC':>6} {'pelvis':>8} {'strides R/L':>12} {'GDI R/L':>13} {'time':>7}")
    for m, res in results.items():
        e = (res.metrics or {}).get("joint_errors", {})
        strides = (res.events or {}).get("strides", {})
        gdi = res.gdi or {}
        g = "/".join(f"{(gdi.get(s) or {}).get('gdi', float('nan')):.0f}" for s in ("r", "l"))
        wall = (res.diagnostics.get("timings") or {}).get("wall_time_s", float("nan"))
        print(
            f"{m:<10} {e.get('mean_angle_rmsd_deg', float('nan')):>9.2f}° {e.get('mean_angle_cc', float('nan')):>6.2f} "
            f"{e.get('mean_translation_rmsd_cm', float('nan')):>6.2f}cm "
            f"{len(strides.get('r', [])):>6}/{len(strides.get('l', [])):<5} {g:>13} {wall:>6.1f}s"
            + ("  FLAGGED" if res.flagged else "")
        )
    print()
    print(f"results: {out / 'results' / folder.name}")
    print(f"tables:  {out / 'tables'} (table_i/ii/iii .csv .md .tex)")
    print(f"report:  {report}")
    print(f"report written in {time.perf_counter() - estimated:.0f} s; done in {time.perf_counter() - start:.0f} s")
    return 1 if outcome.failed or outcome.flagged else 0
