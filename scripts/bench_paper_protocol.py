"""The paper's protocol on simulated paper2021 sessions, every method on the same sessions.

For each seed (one subject each), simulate a 60 s treadmill trial, run each method,
and measure against the simulated truth (put on the camera clock, as every estimate
is: :func:`gaitsam.study.protocol.truth_times_on_camera_clock`):

- joint angles: mean angle RMSD (deg) and pelvis translation RMSD (cm), first second left out;
- stride lengths: per-subject RMSD and NRMSD of the matched strides (Table II), and the
  raw-marker strides beside them;
- GDI: every stride scored leave one subject out against the truth's strides of the other
  seeds; |ΔGDI| = |method − truth| of the per-subject means;
- heel strikes: median |error| of the right heel strikes against the simulator's own
  (``truth.sensors["right_heel_strikes"]``), and against the same detector on the truth;
- CPU and wall time of each estimate (``time.process_time`` plus the forked workers': :func:`cpu_seconds`),
  and the machine's load.

By default seed ``k`` walks a distinct Fukuchi 2018 subject (``--subjects distinct``:
:data:`gaitsam.study.protocol.DISTINCT_SUBJECT_MOTIONS`), so that the leave-one-subject-out
basis has the between-subject variance the paper's had; ``--subjects preset`` walks the
preset's one motion for every seed (the old, degenerate protocol).

Writes ``scripts/results/bench_paper_protocol_distinct.json`` (``_preset.json`` with ``--subjects preset``;
partial after every seed).

Usage::

    nice -n 10 .venv/bin/python scripts/bench_paper_protocol.py
    .venv/bin/python scripts/bench_paper_protocol.py --seeds 1 2 --duration 20 --methods ekf-fs batch
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench_common import load_sim_config, provenance
from gaitsam.estimators.registry import make_estimator
from gaitsam.gait.gdi import GdiBasis, gait_matrix
from gaitsam.gait.metrics import joint_errors
from gaitsam.gait.normalise import GDI_POINTS
from gaitsam.gait.variables import GAIT_VARIABLES
from gaitsam.io.atomic import atomic_write_text
from gaitsam.sim import simulate_session
from gaitsam.sim.anthropometry import CalibrationErrorConfig
from gaitsam.study import protocol as P
from gaitsam.trajectory import Trajectory

RESULTS = Path(__file__).resolve().parent / "results"
TUNED = RESULTS / "ekf_ca_tuned.toml"
VARIANTS = {
    "ekf-ca-tuned": ("ekf-ca", TUNED, None),
    # The batch without the c1 mean-angle prior: how much of its GDI error is c1's pull towards θ_M.
    "batch-no-c1": ("batch", None, {"mean_angle.enabled": False}),
}
"""Labels that name a method with a config or overrides (``--methods``)."""

PAPER = {
    "ekf-ca": {"mean_angle_rmsd_deg": 3.5, "stride_nrmsd_percent_r": 2.3, "gdi": 98.44},
    "ekf-fs": {"mean_angle_rmsd_deg": 3.5, "stride_nrmsd_percent_r": 1.9, "gdi": 98.38},
    "raw markers": {"stride_rmsd_cm": 2.6, "stride_nrmsd_percent": 3.8},
    "reference": {"gdi": 99.66},
}
"""Mallat et al. 2021, Tables I–II (10 subjects, real data against stereophotogrammetry)."""


def cpu_seconds() -> float:
    """CPU time of this process and of its reaped children: the batch smoother solves its
    windows in forked workers, whose time ``time.process_time`` alone does not see."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def heel_strike_errors_ms(detected: np.ndarray, reference: np.ndarray) -> dict:
    e = np.array(
        [
            detected[np.argmin(np.abs(detected - r))] - r
            for r in reference
            if detected.size and np.min(np.abs(detected - r)) < 0.15
        ]
    )
    return {"n": int(e.size), "median_ms": float(1000 * np.median(e)) if e.size else None,
            "median_abs_ms": float(1000 * np.median(np.abs(e))) if e.size else None}  # fmt: skip


def run_seed(sim_config, seed: int, duration: float, variants: dict, distinct: bool) -> tuple[dict, P.SubjectGait]:
    subject = None
    if distinct:
        subject, _ = P.distinct_subject_of_seed(seed)
        sim_config = P.distinct_subject_config(sim_config, seed)
    session = simulate_session(sim_config, duration=duration, seed=seed)
    if subject is not None:
        # Seeds that share a motion are one subject in the leave-one-subject-out folds.
        session.metadata["participant"] = subject
    t_truth = P.truth_times_on_camera_clock(session)
    out: dict = {"seed": seed, "subject": P.subject_of(session), "motion": session.metadata["motion_source"]}
    out.update({"duration_s": duration, "methods": {}})
    trajectories = {}
    for label, (method, config, overrides) in variants.items():
        est = make_estimator(method, config=config, overrides=overrides)
        wall, cpu = time.perf_counter(), cpu_seconds()
        traj = est.estimate(session)
        wall, cpu = time.perf_counter() - wall, cpu_seconds() - cpu
        trajectories[label] = Trajectory(t=traj.t, q=traj.q, method=method)
        err = joint_errors(traj.t, traj.q, t_truth, session.truth.q, skip_s=1.0)
        out["methods"][label] = {
            "method": method,
            "config": str(config) if config else (f"overrides {overrides}" if overrides else "defaults"),
            "mean_angle_rmsd_deg": err["mean_angle_rmsd_deg"],
            "mean_translation_rmsd_cm": err["mean_translation_rmsd_cm"],
            "knee_rmsd_deg": float(np.mean([err[k]["rmsd"] for k in ("knee_angle_r", "knee_angle_l")])),
            "diverged": bool(traj.diagnostics.get("diverged", False)),
            "cpu_seconds": cpu,
            "wall_seconds": wall,
            "times_real_time_cpu": duration / cpu if cpu > 0 else None,
        }
        print(f"seed {seed} {label}: {err['mean_angle_rmsd_deg']:.2f} deg, {cpu:.1f} s CPU", flush=True)
    gait = P.session_gait(session, trajectories)
    sens = session.truth.sensors
    sim_hs = sens["right_heel_strikes"] * (1 + 1e-6 * float(sens["clock_drift_ppm"])) + float(
        sens["imu_to_camera_offset"]
    )
    truth_hs = gait.reference.events.heel_strikes["r"]
    out["heel_strikes_truth_fk_vs_simulator_ms"] = heel_strike_errors_ms(truth_hs, sim_hs)
    for label, g in [(P.RAW, gait.raw), *gait.methods.items()]:
        entry = out["methods"].setdefault(label, {})
        if g is None:
            continue
        entry["heel_strikes_vs_simulator"] = heel_strike_errors_ms(g.events.heel_strikes["r"], sim_hs)
        entry["heel_strikes_vs_truth_fk"] = heel_strike_errors_ms(g.events.heel_strikes["r"], truth_hs)
        entry["stride_errors"] = P.stride_errors(g, gait.reference)
    return out, gait


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper2021")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--methods", nargs="+", default=["ekf-ca", "ekf-ca-tuned", "ekf-fs", "batch"])
    ap.add_argument(
        "--subjects",
        choices=["distinct", "preset"],
        default="distinct",
        help="distinct: seed k walks distinct Fukuchi subject (k-1) mod 6 (gaitsam.study.protocol."
        "DISTINCT_SUBJECT_MOTIONS); preset: every seed walks the preset's one motion",
    )
    ap.add_argument(
        "--exact-calibration",
        action="store_true",
        help="zero the preset's calibration errors (subject = truth): how much of the error is the calibration's",
    )
    ap.add_argument("--out", type=Path, help="default: results/bench_paper_protocol_{distinct,preset}.json")
    ap.add_argument("--gaits", type=Path, help="pickle the gait analyses here (to re-summarise with --from-gaits)")
    ap.add_argument("--from-gaits", type=Path, help="skip the estimates: re-summarise --out from a --gaits pickle")
    args = ap.parse_args()
    if args.out is None:
        args.out = RESULTS / f"bench_paper_protocol_{args.subjects}.json"
    variants = {m: (m, None, None) for m in args.methods if m not in VARIANTS}
    variants.update({m: VARIANTS[m] for m in args.methods if m in VARIANTS})
    if args.from_gaits:
        with open(args.from_gaits, "rb") as f:
            doc, gaits, labels = pickle.load(f)
        doc["summary_provenance"] = provenance(doc["preset"])  # the estimates' is doc["provenance"]
    else:
        doc, gaits = estimate_all(args, variants)
        labels = list(variants)
        if args.gaits:
            with open(args.gaits, "wb") as f:
                pickle.dump((doc, gaits, labels), f)
    summarise(doc, gaits, labels)
    atomic_write_text(args.out, json.dumps(doc, indent=1, default=float) + "\n")
    print(json.dumps(doc["summary"], indent=1, default=float))


def estimate_all(args, variants: dict) -> tuple[dict, list[P.SubjectGait]]:
    """Every method on every seed; the document is written (partial) after every seed."""
    sim_config = load_sim_config(args.preset)
    if args.exact_calibration:
        sim_config = replace(sim_config, calibration=CalibrationErrorConfig())
    doc = {
        "what": "Mallat et al. 2021's protocol on simulated sessions (joint RMSD, Table II strides, LOSO GDI, heel strikes)",
        "preset": args.preset,
        "subjects": args.subjects,
        "calibration_errors": not args.exact_calibration,
        "seeds": args.seeds,
        "duration_s": args.duration,
        "provenance": provenance(args.preset),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "paper": PAPER,
        "trials": [],
    }
    gaits = []
    start, cpu_start = time.perf_counter(), time.process_time()
    for seed in args.seeds:
        trial, gait = run_seed(sim_config, seed, args.duration, variants, args.subjects == "distinct")
        doc["trials"].append(trial)
        gaits.append(gait)
        doc["load_average"] = os.getloadavg()
        doc["total_wall_seconds"] = time.perf_counter() - start
        doc["total_cpu_seconds"] = time.process_time() - cpu_start
        atomic_write_text(args.out, json.dumps(doc, indent=1, default=float) + "\n")
    return doc, gaits


def summarise(doc: dict, gaits: list[P.SubjectGait], labels: list[str]) -> None:
    """Per-method summary over subjects (Table I–II figures, LOSO and shipped-basis GDI) into ``doc``."""
    loso = P.leave_one_subject_out_gdi(gaits, labels)
    ref = loso.subject_means(P.REFERENCE)
    summary = {}
    for label in [P.RAW, *labels]:
        per = P.per_subject_stride_errors(gaits, label)
        s: dict = {}
        for side in ("r", "l"):
            vals = [v[side] for v in per.values() if side in v]
            s[f"stride_rmsd_cm_{side}"] = float(np.mean([v["rmsd_cm"] for v in vals])) if vals else None
            s[f"stride_nrmsd_percent_{side}"] = float(np.mean([v["nrmsd_percent"] for v in vals])) if vals else None
        if label != P.RAW:
            means = loso.subject_means(label)
            s["gdi_mean"] = float(np.mean(loso.strides(label)))
            s["abs_delta_gdi_mean"] = float(np.mean([abs(means[k] - ref[k]) for k in means if k in ref]))
            rows = [t["methods"][label] for t in doc["trials"]]
            s["mean_angle_rmsd_deg"] = float(np.mean([r["mean_angle_rmsd_deg"] for r in rows]))
            s["mean_translation_rmsd_cm"] = float(np.mean([r["mean_translation_rmsd_cm"] for r in rows]))
            s["times_real_time_cpu"] = float(np.mean([r["times_real_time_cpu"] for r in rows]))
            s["diverged"] = int(sum(r["diverged"] for r in rows))
        hs = [
            t["methods"].get(label, {}).get("heel_strikes_vs_simulator", {}).get("median_abs_ms") for t in doc["trials"]
        ]
        hs = [x for x in hs if x is not None]
        s["heel_strike_median_abs_ms_vs_simulator"] = float(np.median(hs)) if hs else None
        summary[label] = s
    # Beside the leave-one-subject-out basis (a few simulated subjects, narrower than the
    # paper's 9 real ones), the shipped basis of 42 real controls scores the same strides.
    shipped = GdiBasis.load()
    ref_shipped = {g.subject: float(np.mean(shipped.score(g.reference.kinematics))) for g in gaits}
    for label in labels:
        per = {
            g.subject: float(np.mean(shipped.score(g.methods[label].kinematics)))
            for g in gaits
            if label in g.methods and g.methods[label].kinematics
        }
        summary[label]["gdi_mean_shipped_basis"] = float(np.mean(list(per.values())))
        summary[label]["abs_delta_gdi_shipped_basis"] = float(np.mean([abs(per[k] - ref_shipped[k]) for k in per]))
    summary["reference_gdi_mean_shipped_basis"] = float(np.mean(list(ref_shipped.values())))
    summary["reference_gdi_mean"] = float(np.mean(loso.strides(P.REFERENCE)))
    summary["gdi_basis"] = loso.basis
    summary["gdi_notes"] = loso.notes
    summary["gdi_folds"] = loso.folds
    summary["gdi_per_subject"] = {lab: gdi_per_subject(loso.bases, gaits, lab) for lab in labels}
    shipped_bases = dict.fromkeys(loso.bases, shipped)
    summary["gdi_per_subject_shipped_basis"] = {lab: gdi_per_subject(shipped_bases, gaits, lab) for lab in labels}
    doc["summary"] = summary


def gdi_per_subject(bases: dict[str, GdiBasis], gaits: list[P.SubjectGait], label: str) -> dict:
    """Per subject and side: the method's and the reference's mean GDI against the subject's
    basis (``bases``: subject → basis), and where the difference comes from.

    - ``variable_rms_deg``: RMS over the cycle of (method − reference) mean gait vector, per GDI variable;
    - ``features``: each gait feature's share of the change of ``d²`` (the squared distance of the
      mean stride's feature coefficients to the controls' mean), largest first (top 4).
    """
    out: dict = {}
    for subject, basis in bases.items():
        mine = [g for g in gaits if g.subject == subject]
        entry: dict = {}
        for side in ("r", "l"):
            ref = [k for g in mine for k in g.reference.kinematics if k.side == side]
            est = [k for g in mine if label in g.methods for k in g.methods[label].kinematics if k.side == side]
            if not ref or not est:
                continue
            g_ref, g_est = gait_matrix(ref).mean(axis=0), gait_matrix(est).mean(axis=0)
            c_ref = basis.features @ g_ref - basis.control_mean
            c_est = basis.features @ g_est - basis.control_mean
            change = c_est**2 - c_ref**2
            order = np.argsort(-np.abs(change))[:4]
            total = float(np.sum(np.abs(change))) or 1.0
            diff = (g_est - g_ref).reshape(len(GAIT_VARIABLES), GDI_POINTS)
            gdi_ref = float(np.mean(basis.score(ref)))
            gdi_est = float(np.mean(basis.score(est)))
            entry[side] = {
                "n_strides": len(est),
                "n_reference_strides": len(ref),
                "gdi": gdi_est,
                "gdi_reference": gdi_ref,
                "delta_gdi": gdi_est - gdi_ref,
                "variable_rms_deg": {
                    v: float(np.sqrt(np.mean(d**2))) for v, d in zip(GAIT_VARIABLES, diff, strict=True)
                },
                "features": [
                    {
                        "feature": int(j) + 1,
                        "share_of_change": float(abs(change[j]) / total),
                        "d2_change": float(change[j]),
                    }
                    for j in order
                ],
            }
        out[subject] = entry
    return out


if __name__ == "__main__":
    main()
