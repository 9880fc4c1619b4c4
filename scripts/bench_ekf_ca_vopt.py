"""Why EKF-CA fails at the paper's V_opt: ablations, the filter's own uncertainty, and the drift.

EKF-CA with the paper's V_opt (Mallat et al. 2021, Sec. II.D; variances, SI, per 1/60 s
step) at the paper's step, on simulated sessions against their truth (on the camera clock):

- **ablations** per preset (``ideal``: noise-free measurements, true subject, no
  occlusion or flip; ``paper2021``) and seed: the paper's V_opt, then one change at a
  time (cameras only, IMU only, without c1, c2, the accelerometer or the gyroscope, the
  linear constraint form, occlusions dropped, Q in reverse order), beside EKF-CA with the
  variances the training references imply (:func:`gaitsam.estimators.tuning_start.reference_start`
  on seeds 11–14, never on these seeds) and EKF-FS.  Each row: mean joint-angle and
  pelvis-translation RMSD (first second left out), the same over 1–5 s, 5–10 s and after
  10 s (when it leaves the truth), the filter's own mean 1σ of the angles, the median
  NIS per degree of freedom, and the prior innovations' RMS by measurement kind;
- **the trace** of V_opt on seed 1 of each preset at 0.25 … 16 s: the pelvis's vertical
  velocity and acceleration errors, the sacrum accelerometer bias estimate against its
  own 1σ, and the angles' error against the filter's 1σ;
- **the variances the references imply** beside V_opt (ratio per parameter);
- ``--parts chaos``: how far a relative change of 4.4·10⁻¹⁶ in P_0 moves the estimate over a
  60 s trial, at V_opt and with the project's tuning (``scripts/results/ekf_ca_tuned.toml``).

Writes ``scripts/results/bench_ekf_ca_vopt.json`` (``--parts chaos``:
``scripts/results/bench_ekf_ca_vopt_chaos.json``).

Usage::

    nice -n 10 .venv/bin/python scripts/bench_ekf_ca_vopt.py
    nice -n 10 .venv/bin/python scripts/bench_ekf_ca_vopt.py --parts chaos --seeds 1 2 3 --duration 60
    .venv/bin/python scripts/bench_ekf_ca_vopt.py --seeds 1 --duration 10 --presets ideal
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from bench_common import load_sim_config, provenance
from gaitsam.conventions import ROTATION_INDICES, TRANSLATION_INDICES, UNIT_NAMES
from gaitsam.estimators.ekf_ca import V_NAMES, V_OPT, EkfCa, EkfCaConfig
from gaitsam.estimators.registry import make_estimator
from gaitsam.estimators.tuning_start import reference_start
from gaitsam.gait.metrics import joint_errors
from gaitsam.io.atomic import atomic_write_text
from gaitsam.sim import simulate_session

RESULTS = Path(__file__).resolve().parent / "results"
TUNED = RESULTS / "ekf_ca_tuned.toml"
P0_NUDGE = 4.4e-16
"""Relative change of P_0 for the chaos part (two ulps of 1)."""
OFF = 1e10
"""A variance that removes a row kind from the update."""

ABLATIONS: dict[str, dict] = {
    "V_opt": {},
    "cameras only": {"r_a": OFF, "r_omega": OFF},
    "IMU only": {"r_p": OFF, "r_q": OFF, "r_c2": OFF},
    "without c1": {"r_theta": [OFF] * 6},
    "without c2": {"r_c2": OFF},
    "without accelerometer": {"r_a": OFF},
    "without gyroscope": {"r_omega": OFF},
    "linear c1, c2": {"constraint_form": "linear"},
    "occlusions dropped": {"occlusion": "drop"},
    "Q in reverse order": {"q_theta": V_OPT[2], "q_theta_ddot": V_OPT[0]},
}
"""One change at a time from the paper's V_opt at its step."""

WINDOWS_S = ((1.0, 5.0), (5.0, 10.0), (10.0, np.inf))
TRACE_TIMES_S = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
PELVIS_TY = 4  # vertical pelvis translation (gaitsam order)


def window_errors(traj, t_truth, q_truth) -> list[dict]:
    """Mean angle and translation RMSD of ``traj`` in each of WINDOWS_S."""
    out = []
    for lo, hi in WINDOWS_S:
        keep = (traj.t >= lo) & (traj.t < hi)
        if np.count_nonzero(keep) < 10:
            continue
        e = joint_errors(traj.t[keep], traj.q[keep], t_truth, q_truth, skip_s=0.0)
        out.append({"from_s": lo, "to_s": None if np.isinf(hi) else hi, "angle_deg": e["mean_angle_rmsd_deg"],
                    "translation_cm": e["mean_translation_rmsd_cm"]})  # fmt: skip
    return out


def row(traj, t_truth, q_truth, cpu: float) -> dict:
    e = joint_errors(traj.t, traj.q, t_truth, q_truth, skip_s=1.0)
    d = traj.diagnostics
    later = traj.t >= 1.0
    own_sd = np.sqrt(np.clip(np.diagonal(traj.q_cov[later], axis1=1, axis2=2), 0.0, None))
    out = {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "windows": window_errors(traj, t_truth, q_truth),
        "diverged": bool(d.get("diverged", False)),
        "own_angle_sd_deg": float(np.degrees(own_sd[:, ROTATION_INDICES].mean())),
        "own_translation_sd_cm": float(100 * own_sd[:, TRANSLATION_INDICES].mean()),
        "cpu_seconds": cpu,
    }
    if "nis" in d:
        out["median_nis_per_dof"] = float(np.nanmedian(d["nis"] / np.maximum(d["nis_dof"], 1)))
        rms = np.asarray(d["innovation_rms_by_kind"])
        out["prior_innovation_rms"] = {k: float(np.sqrt(np.nanmean(rms[:, i] ** 2))) if np.isfinite(rms[:, i]).any()
                                       else None for i, k in enumerate(d["innovation_kinds"])}  # fmt: skip
    return out


def trace(session, t_truth, config: EkfCaConfig) -> list[dict]:
    """The filter's state against the truth at TRACE_TIMES_S (V_opt's drift)."""
    truth = CubicSpline(t_truth, session.truth.q, axis=0)
    online = EkfCa(config).online(session)
    sacrum = 3 * UNIT_NAMES.index("sacrum")
    out, times = [], list(TRACE_TIMES_S)
    for item in session.measurement_stream():
        online.feed(item)
        run = online.run
        if run is None or not run.initialised or not times or run.t < times[0]:
            continue
        times.pop(0)
        x, sd = run.x, np.sqrt(np.diagonal(run.P))
        n = truth.c.shape[-1]
        e_q, e_v, e_a = x[:n] - truth(run.t), x[n : 2 * n] - truth(run.t, 1), x[2 * n : 3 * n] - truth(run.t, 2)
        b = x[3 * n + sacrum : 3 * n + sacrum + 3]
        out.append({
            "t": run.t,
            "pelvis_ty_velocity_error_m_s": float(e_v[PELVIS_TY]),
            "pelvis_ty_velocity_sd_m_s": float(sd[n + PELVIS_TY]),
            "pelvis_ty_acceleration_error_m_s2": float(e_a[PELVIS_TY]),
            "sacrum_accelerometer_bias_m_s2": b.tolist(),
            "sacrum_accelerometer_bias_sd_m_s2": sd[3 * n + sacrum : 3 * n + sacrum + 3].tolist(),
            "angle_error_rms_deg": float(np.degrees(np.sqrt(np.mean(e_q[ROTATION_INDICES] ** 2)))),
            "angle_sd_rms_deg": float(np.degrees(np.sqrt(np.mean(sd[ROTATION_INDICES] ** 2)))),
            "translation_error_cm": (100 * e_q[TRANSLATION_INDICES]).tolist(),
        })  # fmt: skip
    return out


def chaos(args) -> dict:
    """max |Δq| between runs whose P_0 differs by P0_NUDGE, at V_opt and with the tuned config."""
    sim = load_sim_config(args.presets[-1])
    out: dict = {"p0_relative_change": P0_NUDGE, "preset": args.presets[-1], "tuned_config": str(TUNED), "seeds": {}}
    for seed in args.seeds:
        session = simulate_session(sim, duration=args.duration, seed=seed)
        row = {}
        for label, config in (("V_opt", None), ("tuned", TUNED)):
            a, b = (make_estimator("ekf-ca", config=config, overrides={"p0": p0}).estimate(session)
                    for p0 in (1.0, 1.0 + P0_NUDGE))  # fmt: skip
            n = min(a.t.size, b.t.size)
            row[label] = {
                "max_abs_dq_rad": float(np.max(np.abs(a.q[:n] - b.q[:n]))),
                "same_length": a.t.size == b.t.size,
            }
            print(f"seed {seed} {label}: max |Δq| {row[label]['max_abs_dq_rad']:.3g} rad", flush=True)
        out["seeds"][str(seed)] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["ideal", "paper2021"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[11, 12, 13, 14],
                    help="seeds whose references give the implied variances (never the test seeds)")  # fmt: skip
    ap.add_argument("--train-duration", type=float, default=10.0)
    ap.add_argument("--parts", nargs="+", choices=("ablations", "chaos"), default=["ablations"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if "chaos" in args.parts:
        wall = time.perf_counter()
        doc = {"what": "EKF-CA's sensitivity to the last bit of P_0, at V_opt and tuned",
               "provenance": provenance(args.presets[-1]), "machine": platform.node(), "duration_s": args.duration,
               **chaos(args), "wall_seconds": time.perf_counter() - wall, "load_average_end": os.getloadavg()}  # fmt: skip
        atomic_write_text(args.out or RESULTS / "bench_ekf_ca_vopt_chaos.json", json.dumps(doc, indent=1) + "\n")
        if "ablations" not in args.parts:
            return
    args.out = args.out or RESULTS / "bench_ekf_ca_vopt.json"
    if set(args.seeds) & set(args.train_seeds):
        ap.error("--seeds and --train-seeds must not overlap")
    result: dict = {
        "what": "EKF-CA at the paper's V_opt and step: ablations, own uncertainty, drift; references' variances",
        "provenance": {p: provenance(p) for p in args.presets},
        "machine": platform.node(),
        "duration_s": args.duration,
        "seeds": args.seeds,
        "V_names": list(V_NAMES),
        "V_opt": V_OPT.tolist(),
        "ablations": ABLATIONS,
        "presets": {},
        "load_average_start": os.getloadavg(),
    }
    wall0 = time.perf_counter()
    for preset in args.presets:
        sim = load_sim_config(preset)
        train = []
        for seed in args.train_seeds:
            s = simulate_session(sim, duration=args.train_duration, seed=seed)
            train.append((s, s.truth.times_on_camera_clock(), s.truth.q))
        V_ref = reference_start(train)
        block: dict = {
            "reference_variances": dict(zip(V_NAMES, V_ref.tolist())),
            "V_opt_over_reference": dict(zip(V_NAMES, (V_OPT / V_ref).tolist())),
            "seeds": {},
        }
        implied = f"references' variances (seeds {args.train_seeds[0]}-{args.train_seeds[-1]})"
        variants = {**{k: ("ekf-ca", v) for k, v in ABLATIONS.items()},
                    implied: ("ekf-ca", {**dict(zip(V_NAMES[:7], V_ref[:7].tolist())), "r_theta": V_ref[7:].tolist()}),
                    "EKF-FS (paper tuning)": ("ekf-fs", {})}  # fmt: skip
        for seed in args.seeds:
            session = simulate_session(sim, duration=args.duration, seed=seed)
            t_truth = session.truth.times_on_camera_clock()
            rows = {}
            for label, (method, overrides) in variants.items():
                est = EkfCa(EkfCaConfig(**overrides)) if method == "ekf-ca" else make_estimator(method)
                cpu = time.process_time()
                traj = est.estimate(session)
                rows[label] = row(traj, t_truth, session.truth.q, time.process_time() - cpu)
                r = rows[label]
                print(f"{preset} seed {seed} {label:34s} {r['mean_angle_rmsd_deg']:6.2f} deg "
                      f"{r['mean_translation_rmsd_cm']:7.2f} cm  own 1σ {r['own_angle_sd_deg']:5.2f} deg", flush=True)  # fmt: skip
            block["seeds"][str(seed)] = rows
            if seed == args.seeds[0]:
                block["trace_V_opt_seed"] = seed
                block["trace_V_opt"] = trace(session, t_truth, EkfCaConfig())
        labels = list(variants)
        block["mean_over_seeds"] = {
            label: {
                k: float(np.mean([block["seeds"][str(s)][label][k] for s in args.seeds]))
                for k in ("mean_angle_rmsd_deg", "mean_translation_rmsd_cm", "own_angle_sd_deg")
            }
            for label in labels
        }
        result["presets"][preset] = block
        result["wall_seconds"] = time.perf_counter() - wall0
        result["cpu_seconds"] = time.process_time()
        result["load_average_end"] = os.getloadavg()
        atomic_write_text(args.out, json.dumps(result, indent=1, default=float) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
