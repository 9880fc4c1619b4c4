"""Is the calibration's covariance itself calibrated? (issue 16, honest bands)

``gaitsam calibrate subject`` writes a Monte Carlo covariance ``C`` of the 28 calibrated
quantities (:func:`gaitsam.calibration.uncertainty.parameter_names`), and the calibration
stage propagates it into every method's q covariance.  The bands can only be honest if ``C``
is: across subjects, the calibration's actual error ``e`` (estimate against the simulator's
truth) divided by the predicted ``σ = √C_ii`` must have unit spread, and the NEES
``eᵀ C⁻¹ e`` of the 28-vector must average 28.

For each seed of ``paper2021`` the simulator writes the calibration recordings
(:mod:`gaitsam.sim.calibration_chain`, the same subjects and recordings as
``scripts/bench_calibration.py``'s for the same seed and trial duration; with a 10 s trial the
recorder fails on seed 1, NaN marker poses), and the real ``gaitsam calibrate`` commands run on them for the ``paper``
and ``best`` procedures.  No trial is estimated.  Per procedure and seed:

- **parameters**: ``e``, ``σ`` and ``z = e / σ`` per quantity, the NEES (over the directions
  ``C`` resolves, with their count);
- **coordinates**: the q error the calibration error alone causes (frame-wise inverse
  geometry on the true, artefact-free unit poses with the calibrated subject against the
  truth, as ``scripts/accuracy_budget.py``'s floor), against the stage's predicted ``σ_cal``
  at the same frames, and the stage's linear response to the actual ``e`` (a check of the
  propagation itself, apart from ``C``).

The summary gives, over seeds, the RMS of ``z`` per quantity and per kind (unit rotation,
unit position, hip centre, lengths), the mean NEES against its expectation for a covariance
estimated from the Monte Carlo's N samples (Hotelling: ``d N / (N − d − 1)``, 67 for d = 28 and
N = 50, not d; :func:`expected_nees`), and per DoF
and group the RMS of ``Δq / σ_cal`` and the share of frames inside ``±1.96 σ_cal``.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_calibration_consistency.py --seeds $(seq 1 20) --workers 1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_calibration import (
    SKIP_S,
    Chain,
    _jsonable_report,
    calibrated_subjects,
    close_seed,
    header,
    nees,
    run_and_write,
)

RESULTS = Path(__file__).resolve().parent / "results"
PRESET = "paper2021"
PROCEDURES = ("paper", "best")
FRAME_STEP_S = 0.5
"""The coordinates are compared every this (the error is constant, the posture samples the gait cycle: 118 frames of a 60 s trial)."""


def kind_of(name: str) -> str:
    """The family of a calibrated quantity, for the summary."""
    if ".rotation_" in name:
        return name.split(".")[0] + ".rotation"
    if ".position_" in name:
        return name.split(".")[0] + ".position"
    if name.startswith("hip_centre"):
        return "hip_centre"
    return "segment_length"


def _kinds(names: list[str]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        out.setdefault(kind_of(n), []).append(i)
    return out


def expected_nees(dof: int, samples: int) -> float:
    """The mean NEES of a consistent covariance estimated from ``samples`` Monte Carlo draws about
    the estimate (a Wishart matrix with ``samples`` degrees of freedom): ``E[C⁻¹] = Σ⁻¹ N / (N − d − 1)``,
    so ``d N / (N − d − 1)``: 67 for 28 quantities and 50 samples, not 28."""
    return dof * samples / (samples - dof - 1) if samples > dof + 1 else float("inf")


def nees_quantile(value: float, dof: int, samples: int) -> float:
    """Where ``value`` falls in the NEES's distribution for a consistent Monte Carlo covariance:
    Hotelling's ``T² (N − d + 1) / (d N) ~ F(d, N − d + 1)``."""
    from scipy.stats import f

    if samples <= dof:
        return float("nan")
    return float(f.cdf(value * (samples - dof + 1) / (dof * samples), dof, samples - dof + 1))


def coordinate_check(chain: Chain, subject, e: np.ndarray, C: np.ndarray) -> dict:
    """The q error the calibration error causes, against the stage's σ_cal, at one frame per FRAME_STEP_S."""
    import pinocchio as pin

    from accuracy_budget import inverse_geometry_trajectory
    from gaitsam.calibration.uncertainty import coordinate_covariance, perturbed_subject, resolve
    from gaitsam.conventions import COORDINATE_NAMES, UNIT_NAMES
    from gaitsam.model import LowerLimbModel

    truth = chain.session.truth
    dt_s = float(np.median(np.diff(truth.t)))
    skip, stride = round(SKIP_S / dt_s), max(1, round(FRAME_STEP_S / dt_s))
    t, Q = truth.t[skip::stride], truth.q[skip::stride]
    true_model = LowerLimbModel(chain.truth_subject)
    poses = {u: true_model.unit_poses_batch(Q, u) for u in UNIT_NAMES}
    model = LowerLimbModel(subject)
    Q_ik, fit = inverse_geometry_trajectory(model, poses, Q)
    dq = Q_ik - Q  # what the calibration error alone puts into q
    cov = coordinate_covariance(subject, Q_ik, C, model=model)
    sigma = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    # The stage's linear response to the actual error: the true subject is the calibrated one
    # moved by -e; re-solving the calibrated estimate's unit poses with it gives Q - Q_ik.
    back = LowerLimbModel(perturbed_subject(subject, -e))
    fids = [model.frame_id(u) for u in subject.units]
    lin = []
    for qi in Q_ik:
        pin.framesForwardKinematics(model.model, model.data, model.to_pin(qi))
        Z_inv = [model.data.oMf[f].inverse() for f in fids]
        lin.append(qi - resolve(back, Z_inv, fids, qi))
    lin = np.asarray(lin)
    ok = np.isfinite(sigma).all(axis=1) & (sigma > 0).all(axis=1)
    out: dict = {"frames": int(t.size), "frames_used": int(ok.sum()), "fit": fit, "per_dof": {}}
    for j, n in enumerate(COORDINATE_NAMES):
        z = dq[ok, j] / sigma[ok, j]
        out["per_dof"][n] = {
            "rms_error": float(np.sqrt(np.mean(dq[ok, j] ** 2))),
            "rms_sigma": float(np.sqrt(np.mean(sigma[ok, j] ** 2))),
            "rms_z": float(np.sqrt(np.mean(z**2))),
            "within_1.96": float(np.mean(np.abs(z) <= 1.96)),
            "linear_response_rms_miss": float(np.sqrt(np.mean((lin[ok, j] - dq[ok, j]) ** 2))),
        }
    return out


def run_seed(task: dict) -> dict:
    """The calibration chain of one seed (no trial estimation), both procedures."""
    from gaitsam.calibration.uncertainty import calibration_covariance, calibration_parameters, parameter_names
    from gaitsam.subject import Subject

    os.environ["GAITSAM_SMOOTHER_WORKERS"] = "1"
    seed = task["seed"]
    work = Path(tempfile.mkdtemp(prefix=f"bench_calibration_consistency_{seed}_"))
    out: dict = {"seed": seed, "load_average_1min_start": os.getloadavg()[0], "procedures": {}}
    cpu, wall = time.process_time(), time.perf_counter()
    try:
        chain = Chain(seed, task["duration"], work)
        try:
            chain.run_cli()
        except RuntimeError as e:
            out["refused"] = {"units": str(e)}
            return out
        names = parameter_names()
        for procedure, path in calibrated_subjects(chain, PROCEDURES, out, uncertainty_samples=task.get("samples")):
            subject = Subject.load(path)
            C, source = calibration_covariance(subject)
            e = calibration_parameters(subject, chain.truth_subject)
            sigma = np.sqrt(np.diag(C))
            value, rank = nees(e, C)
            entry = {
                "source": source,
                "samples": int(subject.calibration_uncertainty.get("samples", 0)),
                "error": dict(zip(names, e.tolist())),
                "sigma": dict(zip(names, sigma.tolist())),
                "z": dict(zip(names, (e / sigma).tolist())),
                "nees": value,
                "nees_dof": rank,
                "nees_by_kind": {k: nees(e[idx], C[np.ix_(idx, idx)])[0] for k, idx in _kinds(names).items()},
                "covariance": C.tolist(),
            }
            if task.get("coordinates", True):
                entry["coordinates"] = coordinate_check(chain, subject, e, C)
            out["procedures"][procedure] = entry
            print(f"[seed {seed}] {procedure}: NEES {value:.1f} over {rank}", flush=True)
    finally:
        close_seed(out, work, cpu, wall)
    return out


# ============================================================================ summary
def summarise(seeds: list[dict]) -> dict:
    from gaitsam.gait.coverage import DOF_GROUPS

    out: dict = {}
    for procedure in PROCEDURES:
        rows = [s["procedures"][procedure] for s in seeds if procedure in s.get("procedures", {})]
        if not rows:
            continue
        names = list(rows[0]["z"])
        z = np.array([[r["z"][n] for n in names] for r in rows])
        e = np.array([[r["error"][n] for n in names] for r in rows])
        sigma = np.array([[r["sigma"][n] for n in names] for r in rows])
        nees_values = np.array([r["nees"] for r in rows])
        dof = int(np.median([r["nees_dof"] for r in rows]))
        kinds = _kinds(names)
        samples = int(np.median([r["samples"] for r in rows]))
        quantiles = [nees_quantile(r["nees"], r["nees_dof"], r["samples"]) for r in rows]
        entry = {
            "seeds": [s["seed"] for s in seeds if procedure in s.get("procedures", {})],
            "rms_z": {n: float(np.sqrt(np.mean(z[:, i] ** 2))) for i, n in enumerate(names)},
            "rms_error": {n: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, n in enumerate(names)},
            "rms_sigma": {n: float(np.sqrt(np.mean(sigma[:, i] ** 2))) for i, n in enumerate(names)},
            "mean_error": {n: float(np.mean(e[:, i])) for i, n in enumerate(names)},
            "rms_z_by_kind": {k: float(np.sqrt(np.mean(z[:, idx] ** 2))) for k, idx in kinds.items()},
            "rms_z_all": float(np.sqrt(np.mean(z**2))),
            "within_1.96_all": float(np.mean(np.abs(z) <= 1.96)),
            "nees_mean": float(nees_values.mean()),
            "nees_by_kind_mean": {
                k: float(np.mean([r["nees_by_kind"][k] for r in rows if "nees_by_kind" in r] or [np.nan]))
                for k in kinds
            },
            "nees_by_kind_dof": {k: len(idx) for k, idx in kinds.items()},
            "nees_median": float(np.median(nees_values)),
            "nees_dof": dof,
            "nees_expected_mean_with_these_samples": expected_nees(dof, samples),
            "nees_quantiles": quantiles,
            "nees_share_inside_central_95": float(np.mean([0.025 <= x <= 0.975 for x in quantiles])),
            "nees_by_kind_expected_mean": {k: expected_nees(len(idx), samples) for k, idx in kinds.items()},
            "units": "rad for rotations, m for positions and lengths",
        }
        coords = [r["coordinates"] for r in rows if "coordinates" in r]
        if coords:
            per_dof = {}
            for n in coords[0]["per_dof"]:
                d = [c["per_dof"][n] for c in coords]
                per_dof[n] = {
                    "rms_error": float(np.sqrt(np.mean([x["rms_error"] ** 2 for x in d]))),
                    "rms_sigma": float(np.sqrt(np.mean([x["rms_sigma"] ** 2 for x in d]))),
                    "rms_z": float(np.sqrt(np.mean([x["rms_z"] ** 2 for x in d]))),
                    "within_1.96": float(np.mean([x["within_1.96"] for x in d])),
                    "linear_response_rms_miss": float(
                        np.sqrt(np.mean([x["linear_response_rms_miss"] ** 2 for x in d]))
                    ),
                }
            entry["coordinates"] = {
                "per_dof": per_dof,
                "groups": {
                    g: {
                        "rms_z": float(np.sqrt(np.mean([per_dof[n]["rms_z"] ** 2 for n in dofs]))),
                        "within_1.96": float(np.mean([per_dof[n]["within_1.96"] for n in dofs])),
                    }
                    for g, dofs in DOF_GROUPS.items()
                },
                "units": "rad for rotations, m for translations",
            }
        out[procedure] = entry
    return out


def write(path: Path, args, seeds: list[dict], complete: bool) -> None:
    from gaitsam.io.atomic import atomic_write_text

    doc = {
        **header("scripts/bench_calibration_consistency.py", args, complete),
        "monte_carlo_samples": args.samples or "calibrate subject's default",
        "frame_step_s": FRAME_STEP_S,
        "summary": summarise(seeds),
        "per_seed": sorted(seeds, key=lambda s: s["seed"]),
    }
    atomic_write_text(path, json.dumps(doc, indent=1, default=_jsonable_report) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 21)))
    ap.add_argument(
        "--duration",
        type=float,
        default=60.0,
        help="trial duration (s): the recordings reuse its truth (mean posture, cameras), as bench_calibration's",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--samples", type=int, default=None, help="Monte Carlo samples of calibrate subject (default: its own, 50)"
    )
    ap.add_argument("--no-coordinates", action="store_true", help="the 28 quantities only, no inverse geometry")
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_calibration_consistency.json")
    args = ap.parse_args(argv)
    tasks = [
        {"seed": s, "duration": args.duration, "coordinates": not args.no_coordinates, "samples": args.samples}
        for s in args.seeds
    ]
    seeds = run_and_write(tasks, args, run_seed, write)
    summary = summarise(seeds)
    print(
        json.dumps(
            {p: {k: s[k] for k in ("rms_z_by_kind", "nees_mean", "nees_dof")} for p, s in summary.items()}, indent=1
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
