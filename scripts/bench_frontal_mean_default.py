"""Should c1 centred on the subject's frontal mean angles be the default? (issue 17, issue 20's real motion)

Two arms on the same sessions, side by side:

- ``shipped``: the shipped configs, c1 towards the paper's θ_M;
- ``frontal``: c1 towards μ, the subject's mean posture, a variable with the prior N(θ_M, σ_μ²),
  σ_μ = 10° for hip adduction, hip rotation and subtalar and 0.01° (θ_M kept) for the sagittal
  angles, no stance-chain prior (:data:`FRONTAL`).

Subcommands:

- ``sim``: ``batch`` and ``fixed-lag`` (offline, through the pipeline, as ``bench_problem.py
  --parts accuracy`` runs them: :func:`bench_problem.run_offline`, one fresh process each) on a
  preset's simulated sessions, ``--duration`` s.  Mean joint-angle RMSD (15 angles, deg) and
  pelvis translation RMSD (cm) against the truth on the camera clock, first second skipped;
  the fixed-lag smoother's final (smoothed) estimate, its filtered one beside it.
- ``real``: ``bench_real_motion.py``'s sessions (every walking marker trial of ``../shared/data``
  driving the ``paper2021`` simulator, with the preset's calibration errors, and without them:
  ``nocal``), ``batch`` and ``fixed-lag`` with each arm, against the same-model reference.
- ``decide``: reads those JSONs and applies the rule: the frontal arm becomes the default only
  if, for batch and fixed-lag alike, the mean over seeds 1–5 and over 21–25 (``paper2021``) is
  not worse by more than 0.05°, no single simulated trial (``paper2021`` and ``hard``) is worse
  by more than 0.2°, and the real-motion mean (calibration errors in) is not worse by more than
  0.1°.

Every JSON is rewritten atomically after each run; ``--resume`` keeps the runs already in it.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_frontal_mean_default.py sim --preset paper2021 \\
        --seeds 1 2 3 4 5 21 22 23 24 25 --cache /tmp/h39/cache
    nice -n 10 .venv/bin/python scripts/bench_frontal_mean_default.py sim --preset hard --seeds 1 2 3 \\
        --cache /tmp/h39/cache --out scripts/results/bench_frontal_mean_default_hard.json
    nice -n 10 .venv/bin/python scripts/bench_frontal_mean_default.py real --seeds 1 2 3
    .venv/bin/python scripts/bench_frontal_mean_default.py decide
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import time
from pathlib import Path

import numpy as np

from bench_problem import _jsonable

RESULTS = Path(__file__).resolve().parent / "results"
FRONTAL = {
    "mean_angle.subject_mean": True,
    "mean_angle.subject_sigma_deg": [0.01, 10.0, 10.0, 0.01, 0.01, 10.0],
    "mean_angle.subject_chain_sigma_deg": 0.0,
}
"""Per leg joint: hip flexion, adduction, rotation, knee, ankle, subtalar (deg)."""
ARMS = {"shipped": {}, "frontal": FRONTAL}
METHODS = ("batch", "fixed-lag")
OUT = {
    "paper2021": RESULTS / "bench_frontal_mean_default.json",
    "hard": RESULTS / "bench_frontal_mean_default_hard.json",
    "real": RESULTS / "bench_frontal_mean_default_real_motion.json",
    "decision": RESULTS / "bench_frontal_mean_default_decision.json",
}
RULE = {
    "mean_worse_by_at_most_deg": 0.05,
    "trial_worse_by_at_most_deg": 0.2,
    "real_motion_mean_worse_by_at_most_deg": 0.1,
    "tuning_seeds": [1, 2, 3, 4, 5],
    "heldout_seeds": [21, 22, 23, 24, 25],
}


def _write(path: Path, doc: dict) -> None:
    from gaitsam.io.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(doc, indent=1, default=_jsonable) + "\n")


def _header(args, what: str) -> dict:
    from bench_common import provenance

    return {
        "script": "scripts/bench_frontal_mean_default.py",
        "what": what,
        "arms": ARMS,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "provenance": provenance("paper2021"),
        "machine": {"cpus": os.cpu_count(), "load_average_at_start": list(os.getloadavg())},
        "complete": False,
    }


def _pairs(runs: list[dict], key) -> list[dict]:
    """Per (group..., method): the two arms' figure ``key(run)`` and their difference, frontal − shipped."""
    by = {}
    for r in runs:
        if "error" in r:
            continue
        by.setdefault(r["group"], {})[r["arm"]] = key(r)
    return [
        {"group": list(g), "shipped": a["shipped"], "frontal": a["frontal"], "diff": a["frontal"] - a["shipped"]}
        for g, a in by.items()
        if "shipped" in a and "frontal" in a
    ]


# ============================================================================ simulated sessions
def cmd_sim(args) -> None:
    from bench_problem import _in_process, run_offline, session_folder

    out = args.out or OUT.get(args.preset, RESULTS / f"bench_frontal_mean_default_{args.preset}.json")
    previous = json.loads(out.read_text()) if args.resume and out.is_file() else None
    doc = _header(args, f"{args.preset} simulated sessions, {args.duration:g} s: shipped c1 against frontal μ")
    doc["settings"] = {"preset": args.preset, "seeds": args.seeds, "duration_s": args.duration, "methods": args.methods}
    runs = [r for r in previous["runs"] if "error" not in r] if previous else []
    if previous:  # --resume: the earlier invocations' runs count as this one's
        doc["created"] = previous["created"]
        doc["invocations"] = [*previous.get("invocations", [previous["settings"]]), doc["settings"]]
    done = {(r["seed"], r["method"], r["arm"]) for r in runs}
    doc["runs"] = runs
    cache = args.cache
    cache.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        folder = session_folder(cache, args.preset, None, seed, args.duration)
        for method in args.methods:
            for arm, overrides in ARMS.items():
                if (seed, method, arm) in done:
                    continue
                r = _in_process(run_offline, folder, method, None, overrides)
                row = {"seed": seed, "method": method, "arm": arm}
                if "error" in r:
                    row["error"] = r["error"]
                else:
                    row.update({k: r[k] for k in ("wall_s", "cpu_s", "load_average_1min", "nodes", "accuracy")})
                    if "accuracy_filtered" in r:
                        row["accuracy_filtered"] = r["accuracy_filtered"]
                runs.append(row)
                acc = row.get("accuracy", {}).get("mean_angle_rmsd_deg", float("nan"))
                print(
                    f"{args.preset} seed {seed} {method} {arm}: {acc:.3f} deg, cpu {row.get('cpu_s', 0):.0f} s, "
                    f"load {os.getloadavg()[0]:.1f}" + (f" ERROR {row['error']}" if "error" in row else ""),
                    flush=True,
                )
                doc["summary"] = summarise_sim(runs)
                _write(out, doc)
    doc["summary"] = summarise_sim(runs)
    doc["complete"] = all(
        (s, m, a) in {(r["seed"], r["method"], r["arm"]) for r in runs if "error" not in r}
        for s in sorted({*args.seeds, *(r["seed"] for r in runs)})
        for m in METHODS
        for a in ARMS
    )
    doc["machine"]["load_average_at_end"] = list(os.getloadavg())
    _write(out, doc)
    print(json.dumps(doc["summary"], indent=1))


def summarise_sim(runs: list[dict]) -> dict:
    """Per method and seed set: mean of each arm, mean difference, worst single trial."""
    rows = [{**r, "group": (r["method"], r["seed"])} for r in runs]
    out: dict = {}
    for figure, key in (
        ("mean_angle_rmsd_deg", lambda r: r["accuracy"]["mean_angle_rmsd_deg"]),
        ("mean_translation_rmsd_cm", lambda r: r["accuracy"]["mean_translation_rmsd_cm"]),
    ):
        pairs = _pairs(rows, key)
        for method in METHODS:
            mine = [p for p in pairs if p["group"][0] == method]
            for name, seeds in (("tuning", RULE["tuning_seeds"]), ("heldout", RULE["heldout_seeds"]), ("all", None)):
                sel = [p for p in mine if seeds is None or p["group"][1] in seeds]
                if not sel:
                    continue
                entry = out.setdefault(method, {}).setdefault(name, {"seeds": [p["group"][1] for p in sel]})
                entry[figure] = {
                    "shipped": float(np.mean([p["shipped"] for p in sel])),
                    "frontal": float(np.mean([p["frontal"] for p in sel])),
                    "mean_diff": float(np.mean([p["diff"] for p in sel])),
                    "max_trial_diff": float(max(p["diff"] for p in sel)),
                    "per_seed_diff": {str(p["group"][1]): p["diff"] for p in sel},
                }
    return out


# ============================================================================ real motion
def cmd_real(args) -> None:
    import bench_real_motion as brm

    # bench_real_motion's "*-subject-mean" rows take their overrides from this global.
    brm.SUBJECT_MEAN = FRONTAL
    methods = ("batch", "fixed-lag", "batch-subject-mean", "fixed-lag-subject-mean")
    out = args.out or OUT["real"]
    previous = json.loads(out.read_text()) if args.resume and out.is_file() else None
    doc = _header(
        args,
        "bench_real_motion.py's sessions (paper2021 calibration errors, and nocal): shipped c1 "
        "(batch, fixed-lag) against frontal μ (batch-subject-mean, fixed-lag-subject-mean)",
    )
    doc["settings"] = {
        "seeds": args.seeds,
        "skip_s": args.skip,
        "methods": list(methods),
        "subject_mean_overrides": FRONTAL,
    }
    runs = previous["runs"] if previous else []
    done = {(r["trial"], r["seed"]) for r in runs}
    doc["runs"] = runs
    trials = brm.walking_trials()
    if not trials:
        raise SystemExit(f"no walking trials found under {brm.SHARED}")
    for seed in args.seeds:
        for trial in trials:
            name = Path(trial["trial"]).name
            if (name, seed) in done:
                continue
            start = time.process_time()
            r = brm.run_trial(trial, seed, "paper2021", args.skip, methods)
            r["cpu_s"] = time.process_time() - start
            r["load_average_1min"] = os.getloadavg()[0]
            runs.append(r)
            figures = {row["method"]: row.get("same_model", {}).get("mean_angle_rmsd_deg") for row in r["paper2021"]}
            print(f"{name} seed {seed}: {figures}", flush=True)
            doc["summary"] = summarise_real(runs)
            _write(out, doc)
    doc["summary"] = summarise_real(runs)
    doc["complete"] = True
    doc["machine"]["load_average_at_end"] = list(os.getloadavg())
    _write(out, doc)
    print(json.dumps(doc["summary"], indent=1))


def summarise_real(runs: list[dict]) -> dict:
    """Per variant and method: the arms' mean same-model angle RMSD over every (trial, seed), and per trial."""
    out: dict = {}
    for variant in ("paper2021", "nocal"):
        for method in METHODS:
            diffs, shipped, frontal, per_trial = [], [], [], {}
            for r in runs:
                rows = {row["method"]: row for row in r.get(variant, []) if "same_model" in row}
                a, b = rows.get(method), rows.get(f"{method}-subject-mean")
                if a is None or b is None:
                    continue
                sa, sb = a["same_model"]["mean_angle_rmsd_deg"], b["same_model"]["mean_angle_rmsd_deg"]
                shipped.append(sa)
                frontal.append(sb)
                diffs.append(sb - sa)
                per_trial.setdefault(r["trial"], []).append(sb - sa)
            if diffs:
                out.setdefault(variant, {})[method] = {
                    "trials_x_seeds": len(diffs),
                    "shipped_deg": float(np.mean(shipped)),
                    "frontal_deg": float(np.mean(frontal)),
                    "mean_diff_deg": float(np.mean(diffs)),
                    "max_diff_deg": float(max(diffs)),
                    "per_trial_mean_diff_deg": {k: float(np.mean(v)) for k, v in sorted(per_trial.items())},
                }
    return out


# ============================================================================ the rule
def cmd_decide(args) -> None:
    docs = {k: json.loads(OUT[k].read_text()) for k in ("paper2021", "hard", "real") if OUT[k].is_file()}
    checks = []
    for method in METHODS:
        sim = docs.get("paper2021", {}).get("summary", {}).get(method, {})
        for name, limit in (
            ("tuning", RULE["mean_worse_by_at_most_deg"]),
            ("heldout", RULE["mean_worse_by_at_most_deg"]),
        ):
            e = sim.get(name, {}).get("mean_angle_rmsd_deg")
            check = _check(f"{method}: paper2021 {name} mean", e and e["mean_diff"], limit, e and sim[name]["seeds"])
            check["seeds_missing"] = sorted(set(RULE[f"{name}_seeds"]) - set(check["over"] or []))
            checks.append(check)
        for preset in ("paper2021", "hard"):
            e = docs.get(preset, {}).get("summary", {}).get(method, {}).get("all", {}).get("mean_angle_rmsd_deg")
            seeds = docs.get(preset, {}).get("summary", {}).get(method, {}).get("all", {}).get("seeds")
            checks.append(
                _check(
                    f"{method}: {preset} worst trial",
                    e and e["max_trial_diff"],
                    RULE["trial_worse_by_at_most_deg"],
                    seeds,
                )
            )
        e = docs.get("real", {}).get("summary", {}).get("paper2021", {}).get(method)
        checks.append(
            _check(
                f"{method}: real-motion mean (calibration errors)",
                e and e["mean_diff_deg"],
                RULE["real_motion_mean_worse_by_at_most_deg"],
                e and e["trials_x_seeds"],
            )
        )
    measured = all(c["value_deg"] is not None for c in checks)
    doc = {
        "script": "scripts/bench_frontal_mean_default.py decide",
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "rule": RULE,
        "frontal_overrides": FRONTAL,
        "inputs": {k: str(OUT[k].relative_to(RESULTS.parents[1])) for k in docs},
        "inputs_complete": {k: d.get("complete") for k, d in docs.items()},
        "checks": checks,
        "failed": [c for c in checks if c["passed"] is False],
        "all_measured": measured and not any(c.get("seeds_missing") for c in checks),
        "make_default": measured and all(c["passed"] for c in checks),
    }
    _write(OUT["decision"], doc)
    for c in checks:
        v = "n/a" if c["value_deg"] is None else f"{c['value_deg']:+.3f}"
        missing = f", seeds missing {c['seeds_missing']}" if c.get("seeds_missing") else ""
        print(
            f"{'PASS' if c['passed'] else 'FAIL' if c['passed'] is False else '----'} {c['check']}: {v} "
            f"(limit +{c['limit_deg']}{missing})"
        )
    print(f"make default: {doc['make_default']}  (wrote {OUT['decision']})")


def _check(name: str, value, limit: float, over) -> dict:
    return {
        "check": name,
        "value_deg": None if value is None else float(value),
        "limit_deg": limit,
        "over": over,
        "passed": None if value is None else bool(value <= limit),
        "excess_deg": None if value is None else float(max(0.0, value - limit)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    sim = sub.add_parser("sim")
    sim.add_argument("--preset", default="paper2021")
    sim.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 21, 22, 23, 24, 25])
    sim.add_argument("--duration", type=float, default=60.0)
    sim.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    sim.add_argument("--cache", type=Path, default=Path("/tmp/h39/cache"))
    sim.add_argument("--out", type=Path, default=None)
    sim.add_argument("--resume", action="store_true")
    real = sub.add_parser("real")
    real.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    real.add_argument("--skip", type=float, default=0.5)
    real.add_argument("--out", type=Path, default=None)
    real.add_argument("--resume", action="store_true")
    sub.add_parser("decide")
    args = parser.parse_args()
    {"sim": cmd_sim, "real": cmd_real, "decide": cmd_decide}[args.cmd](args)


if __name__ == "__main__":
    main()
