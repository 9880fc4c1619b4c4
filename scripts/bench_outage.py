"""Benchmark: cameras optional (issue 17 deliverable 4) and the treadmill stance family (issue 14).

On simulated ``paper2021`` sessions, every variant runs on the same session of a seed:

- ``full``: the trial as simulated;
- ``outage``: every marker row of both cameras in ``[t_mid − 2.5, t_mid + 2.5)`` s dropped
  (a 5 s outage mid-trial; the simulator has no outage option, so rows are removed);
- ``imu``: every marker row removed (the IMUs, the kinematic chain and the priors alone);
- ``folder``: the session saved, its ``markers.csv`` deleted and unnamed in ``session.toml``,
  loaded back and estimated by the batch (a session recorded without cameras);

for the batch and the fixed-lag smoother, with the ``[stance]`` family off and on.  Errors
are against the truth on the camera clock (``SessionTruth.times_on_camera_clock``):
mean RMSD over the 15 angles and the 3 pelvis translations, over the trial (first second
skipped), over the outage and over as long after it (the divergence check); the batch's
covariance is checked through the outage (median σ before / inside, 95 % band coverage,
:func:`gaitsam.gait.coverage.band_coverage`).

Writes ``scripts/results/bench_outage.json`` (or ``--out``) atomically.

Usage::

    nice -n 10 python scripts/bench_outage.py --seeds 1 2 3 4 5 --duration 30
    nice -n 10 python scripts/bench_outage.py --seeds 21 22 23 --duration 30 --quick \
        --out scripts/results/bench_outage_heldout.json
    python scripts/bench_outage.py --merge A.json B.json   # seeds run separately, one report
"""

from __future__ import annotations

import argparse
import copy
import datetime as dt
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import provenance

RESULTS = Path(__file__).resolve().parent / "results"
OUTAGE_S = 5.0
SKIP_S = 1.0
ALL_RUNS = (
    ("batch", "full", False),
    ("batch", "full", True),
    ("batch", "outage", False),
    ("batch", "outage", True),
    ("batch", "imu", False),
    ("batch", "imu", True),
    ("batch", "folder", True),
    ("fixed-lag", "full", False),
    ("fixed-lag", "outage", False),
    ("fixed-lag", "outage", True),
    ("fixed-lag", "imu", True),
    ("fixed-lag", "imu", False),
)
QUICK_RUNS = tuple(r for r in ALL_RUNS if r[1] != "folder" and not (r[0] == "fixed-lag" and r[1] == "imu"))
"""``--quick`` (held-out seeds): what the stance decision rests on."""


def errors(traj, session, t0: float | None = None, t1: float | None = None) -> dict:
    from gaitsam.conventions import COORDINATE_NAMES
    from gaitsam.gait.metrics import joint_errors

    t_ref, q_ref = session.truth.times_on_camera_clock(), session.truth.q
    if t0 is not None:
        keep = (t_ref >= t0) & (t_ref < t1)
        t_ref, q_ref = t_ref[keep], q_ref[keep]
    e = joint_errors(traj.t, traj.q, t_ref, q_ref, skip_s=SKIP_S if t0 is None else 0.0)
    # Without cameras nothing observes where the pelvis is in R0, only how it moves: the
    # translation error once its mean offset over the interval is removed.
    t_from = t_ref[0] + (SKIP_S if t0 is None else 0.0)
    inside = (t_ref >= t_from) & (t_ref >= traj.t[0]) & (t_ref <= traj.t[-1])
    d = np.column_stack([np.interp(t_ref[inside], traj.t, traj.q[:, j]) for j in (3, 4, 5)]) - q_ref[inside, 3:6]
    about_mean = float(100 * np.mean(np.sqrt(np.mean((d - d.mean(axis=0)) ** 2, axis=0))))
    return {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "mean_translation_rmsd_about_mean_cm": about_mean,
        "per_dof_rmsd": {name: value["rmsd"] for name, value in e.items() if isinstance(value, dict)},
        "per_dof_mean_error": {
            name: float(np.mean(np.interp(t_ref[inside], traj.t, traj.q[:, j]) - q_ref[inside, j]))
            * (100.0 if j in (3, 4, 5) else 180.0 / np.pi)
            for j, name in enumerate(COORDINATE_NAMES)
        },
        "unit_position_error_cm": unit_position_errors(traj, session, t_ref[inside], q_ref[inside]),
    }


def unit_position_errors(traj, session, t_ref: np.ndarray, q_ref: np.ndarray) -> dict:
    """Each unit's position error in R0 (X forward, Y up, Z right; cm), through the model's kinematics:
    RMS and mean per axis.  Over an outage it says which unit drifts and where (the heels apart, say)."""
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(session.subject)
    q = np.column_stack([np.interp(t_ref, traj.t, traj.q[:, j]) for j in range(traj.q.shape[1])])
    out = {}
    for unit in session.subject.units:
        e = 100.0 * (model.unit_poses_batch(q, unit)[:, :3, 3] - model.unit_poses_batch(q_ref, unit)[:, :3, 3])
        out[unit] = {"rms_xyz": np.sqrt(np.mean(e**2, axis=0)).tolist(), "mean_xyz": e.mean(axis=0).tolist()}
    return out


def covariance(traj, session, t0: float, t1: float) -> dict | None:
    """σ before and inside [t0, t1), and the 95 % band coverage over the trial and inside."""
    from gaitsam.gait.coverage import band_coverage

    std = traj.q_std()
    if std is None or not np.isfinite(std[:, 6:]).any():
        return None
    t_ref, q_ref = session.truth.times_on_camera_clock(), session.truth.q
    inside = (traj.t >= t0) & (traj.t < t1)
    before = (traj.t >= t0 - (t1 - t0)) & (traj.t < t0)
    angles = slice(6, None)

    def median_deg(mask):
        return float(np.rad2deg(np.nanmedian(std[mask, angles]))) if mask.any() else None

    out = {
        "median_angle_std_deg_before": median_deg(before),
        "median_angle_std_deg_inside": median_deg(inside),
        "median_translation_std_cm_before": float(100 * np.nanmedian(std[before, 3:6])) if before.any() else None,
        "median_translation_std_cm_inside": float(100 * np.nanmedian(std[inside, 3:6])) if inside.any() else None,
    }
    whole = band_coverage(traj.t, traj.q, std, t_ref, q_ref, skip_s=SKIP_S)
    keep = (t_ref >= t0) & (t_ref < t1)
    out["coverage_trial"] = {"overall": whole["overall"], "groups": whole["groups"]}
    if keep.sum() >= 2 and inside.sum() >= 2:
        part = band_coverage(traj.t[inside], traj.q[inside], std[inside], t_ref[keep], q_ref[keep])
        out["coverage_inside"] = {"overall": part["overall"], "groups": part["groups"]}
    return out


def variant_session(session, variant: str, t0: float, t1: float, scratch: Path):
    from gaitsam.session import MarkerObservations, Session

    out = copy.copy(session)
    m = session.markers
    if variant == "outage":
        out.markers = m.select(~((m.t >= t0) & (m.t < t1)))
    elif variant == "imu":
        out.markers = MarkerObservations.empty()
    elif variant == "folder":
        folder = scratch / "no_markers"
        session.save(folder)
        (folder / "markers.csv").unlink()
        toml = folder / "session.toml"
        toml.write_text("".join(line for line in toml.read_text().splitlines(True) if not line.startswith("markers =")))
        out = Session.load(folder)
        assert len(out.markers) == 0
    return out


def run(
    session, method: str, variant: str, stance: bool, t0: float, t1: float, scratch: Path, overrides: dict | None = None
) -> dict:
    from threadpoolctl import threadpool_limits

    from gaitsam import pipeline
    from gaitsam.estimators.registry import make_estimator

    data = variant_session(session, variant, t0, t1, scratch)
    info: dict = {"method": method, "variant": variant, "stance": stance}
    estimator = make_estimator(method, overrides={**(overrides or {}), "stance.enabled": stance, "batch.workers": 1})
    with threadpool_limits(1):
        start, cpu = time.perf_counter(), time.process_time()
        try:
            traj = pipeline.estimate(data, estimator)
        except Exception as e:  # a failure is a result of this benchmark
            info["error"] = f"{type(e).__name__}: {e}"
            return info
        info["wall_s"] = time.perf_counter() - start
        info["cpu_s"] = time.process_time() - cpu
    info["load_average_1min"] = os.getloadavg()[0]
    info["finite"] = bool(np.all(np.isfinite(traj.q)))
    info["trial"] = errors(traj, session)
    info["outage_interval"] = errors(traj, session, t0, t1)
    info["after_outage"] = errors(traj, session, t1, t1 + (t1 - t0))
    problem = getattr(estimator, "problem_", None) or getattr(getattr(estimator, "stream_", None), "problem", None)
    family = next((f for f in getattr(problem, "families", []) if f.name == "stance"), None)
    if family is not None:
        info["stance_nodes"] = family.stance_nodes
        info["pelvis_nodes"] = family.pelvis_nodes
    if method == "batch":
        info["covariance"] = covariance(traj, session, t0, t1)
        info["covariance_notes"] = sorted({w["covariance_note"] for w in estimator.windows_ if "covariance_note" in w})
    return info


def summary(results: list[dict]) -> dict:
    """Means over seeds per (method, variant, stance), and the issue's targets."""
    out: dict = {}
    keys = sorted({(r["method"], r["variant"], r["stance"]) for r in results})
    for method, variant, stance in keys:
        rows = [
            r for r in results if (r["method"], r["variant"], r["stance"]) == (method, variant, stance) and "trial" in r
        ]
        failed = [r["seed"] for r in results if (r["method"], r["variant"], r["stance"]) == (method, variant, stance)]
        failed = sorted(set(failed) - {r["seed"] for r in rows})
        entry: dict = {"seeds": [r["seed"] for r in rows], "failed_seeds": failed}
        for part in ("trial", "outage_interval", "after_outage"):
            if rows:
                entry[part] = {
                    k: float(np.mean([r[part][k] for r in rows]))
                    for k in ("mean_angle_rmsd_deg", "mean_translation_rmsd_cm", "mean_translation_rmsd_about_mean_cm")
                }
        cov = [r["covariance"] for r in rows if r.get("covariance")]
        if cov:
            entry["covariance"] = {
                k: float(np.mean([c[k] for c in cov if c.get(k) is not None]))
                for k in (
                    "median_angle_std_deg_before",
                    "median_angle_std_deg_inside",
                    "median_translation_std_cm_before",
                    "median_translation_std_cm_inside",
                )
                if any(c.get(k) is not None for c in cov)
            }
            entry["covariance"]["coverage_trial"] = float(np.mean([c["coverage_trial"]["overall"] for c in cov]))
            inside = [c["coverage_inside"]["overall"] for c in cov if "coverage_inside" in c]
            if inside:
                entry["covariance"]["coverage_inside"] = float(np.mean(inside))
        if rows:
            entry["cpu_s"] = float(np.mean([r["cpu_s"] for r in rows]))
        out[f"{method}/{variant}/stance_{'on' if stance else 'off'}"] = entry
    targets = {}
    for method in ("batch", "fixed-lag"):
        for stance in (False, True):
            full = out.get(f"{method}/full/stance_off")
            outage = out.get(f"{method}/outage/stance_{'on' if stance else 'off'}")
            if not full or not outage or "trial" not in full or "outage_interval" not in outage:
                continue
            per_seed = {}
            for r in results:
                if (r["method"], r["variant"], r["stance"]) != (method, "outage", stance) or "trial" not in r:
                    continue
                ref = next(
                    x
                    for x in results
                    if (x["method"], x["variant"], x["stance"], x["seed"]) == (method, "full", False, r["seed"])
                )
                per_seed[r["seed"]] = {
                    "angle_ratio": r["outage_interval"]["mean_angle_rmsd_deg"] / ref["trial"]["mean_angle_rmsd_deg"],
                    "translation_ratio": r["outage_interval"]["mean_translation_rmsd_cm"]
                    / ref["trial"]["mean_translation_rmsd_cm"],
                    "after_over_trial": r["after_outage"]["mean_angle_rmsd_deg"] / ref["trial"]["mean_angle_rmsd_deg"],
                }
            ratio = outage["outage_interval"]["mean_angle_rmsd_deg"] / full["trial"]["mean_angle_rmsd_deg"]
            after = outage["after_outage"]["mean_angle_rmsd_deg"] / full["trial"]["mean_angle_rmsd_deg"]
            targets[f"{method}/stance_{'on' if stance else 'off'}"] = {
                "outage_over_trial_angles": ratio,
                "outage_over_trial_translations": outage["outage_interval"]["mean_translation_rmsd_cm"]
                / full["trial"]["mean_translation_rmsd_cm"],
                "target_2x_met_angles": ratio <= 2.0,
                "after_over_trial_angles": after,
                "no_divergence_after": after <= 1.25,
                "per_seed": per_seed,
            }
    out["targets"] = targets
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--preset", default="paper2021")
    parser.add_argument("--outage", type=float, default=OUTAGE_S, help="outage length (s), mid-trial")
    parser.add_argument("--quick", action="store_true", help="only the runs the stance decision rests on")
    parser.add_argument("--methods", nargs="+", default=["batch", "fixed-lag"], help="only these methods' runs")
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="estimator config override for every run, e.g. stance.heel_velocity_sigma_mps=[1.4,0.75,0.31]",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_outage.json")
    parser.add_argument(
        "--merge", type=Path, nargs="+", help="only merge these result files (runs of the same settings on other seeds)"
    )
    args = parser.parse_args(argv)
    if args.merge:
        return merge(args)

    from gaitsam.sim import simulate_session

    runs = [r for r in (QUICK_RUNS if args.quick else ALL_RUNS) if r[0] in args.methods]
    overrides = {}
    for item in args.override:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            parser.error(f"--override {item!r}: the value after = is not JSON")
    args.overrides = overrides
    results: list[dict] = []
    start, cpu = time.perf_counter(), time.process_time()
    t_mid = 0.5 * args.duration
    t0, t1 = t_mid - 0.5 * args.outage, t_mid + 0.5 * args.outage
    for seed in args.seeds:
        session = simulate_session(args.preset, duration=args.duration, seed=seed)
        with tempfile.TemporaryDirectory() as scratch:
            for method, variant, stance in runs:
                if variant == "folder" and seed != args.seeds[0]:
                    continue  # a loading check: the same data as "imu", on the first seed
                info = run(session, method, variant, stance, t0, t1, Path(scratch), overrides)
                info["seed"] = seed
                results.append(info)
                shown = info.get("error") or (
                    f"trial {info['trial']['mean_angle_rmsd_deg']:.2f}°  outage "
                    f"{info['outage_interval']['mean_angle_rmsd_deg']:.2f}° "
                    f"{info['outage_interval']['mean_translation_rmsd_cm']:.1f} cm  after "
                    f"{info['after_outage']['mean_angle_rmsd_deg']:.2f}°"
                )
                print(f"seed {seed} {method:9s} {variant:6s} stance={stance!s:5s} {shown}", flush=True)
        # After every seed, so that an interrupted run keeps what it measured (marked partial).
        write(args, results, t0, t1, start, cpu, partial=seed != args.seeds[-1])
    print(f"wrote {args.out}")
    return 0


def merge(args) -> int:
    """One report from several runs of this script (same preset, duration and outage)."""
    reports = [json.loads(path.read_text()) for path in args.merge]
    for key in ("preset", "duration_s", "outage", "overrides"):
        if any(r.get(key, {}) != reports[0].get(key, {}) for r in reports):
            raise SystemExit(f"--merge: the files differ in {key}; merge runs of the same settings only")
    if any(r.get("partial") for r in reports):
        print("note: a merged file is partial; only its finished seeds are merged")
    out = dict(reports[0])
    out["results"] = [row for r in reports for row in r["results"] if row["seed"] in r["seeds_done"]]
    out["seeds"] = out["seeds_done"] = sorted({row["seed"] for row in out["results"]})
    out["partial"] = False
    out["merged_from"] = [
        {"file": str(path), "commit": r["commit"], "date": r["date"], "seeds": r["seeds_done"], "wall_s": r["wall_s"]}
        for path, r in zip(args.merge, reports)
    ]
    out["summary"] = summary(out["results"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=1, default=float))
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


def write(args, results: list[dict], t0: float, t1: float, start: float, cpu: float, *, partial: bool) -> None:
    report = {
        "benchmark": "bench_outage",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "preset": args.preset,
        "duration_s": args.duration,
        "seeds": args.seeds,
        "overrides": getattr(args, "overrides", {}),
        "outage": {"t0": t0, "t1": t1, "cameras": "both"},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average_end": os.getloadavg()},
        "wall_s": time.perf_counter() - start,
        "cpu_s": time.process_time() - cpu,
        **provenance(args.preset),
        "partial": partial,
        "seeds_done": sorted({r["seed"] for r in results}),
        "summary": summary(results),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=1, default=float))
    os.replace(tmp, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
