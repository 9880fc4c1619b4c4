"""The targets of the one-problem redesign (issue 14), every solver on the same simulated sessions.

Parts (``--parts``, each run separately if wished; each appends its runs to the JSON):

- ``accuracy``: ``paper2021`` seeds 1–5, 60 s: the batch smoother (``batch``; ``fg-ca``
  has the same config, checked and recorded), ``fg-fs`` batch, ``fixed-lag`` and the
  online ``fg-fs`` (``fixed-lag`` with ``fg-fs.toml``).  Mean joint-angle RMSD (deg) and
  pelvis translation RMSD (cm) against the truth on the camera clock
  (``SessionTruth.times_on_camera_clock``), first second skipped.  Targets: batch
  ≤ 2.87° and ≤ 0.66 cm.
- ``online``: online equals offline.  On ``paper2021`` (the accuracy part's runs), the
  ``hard`` preset and every Fukuchi cycle table of ``../shared/data/motion`` driving the
  ``paper2021`` simulator: the fixed-lag final (smoothed) and immediate (filtered)
  estimates against the batch on the same session.  Targets: final within 0.1° of the
  batch's mean angle RMSD, filtered within 0.3°.  The RMS difference between the two
  trajectories themselves is reported beside it.
- ``latency``: every family on (markers, IMU, link, c1, knee limit, motion prior,
  Fourier periodicity, bracelet and camera variables, stance), the session streamed
  frame by frame: CPU time of each camera frame's ``push`` (``time.thread_time``) and the
  estimator's own wall ``timings_``, per minute; peak RSS (``/proc/self/status``) and
  RSS per minute.  Targets: fixed-lag p95 ≤ 5 ms, p99 ≤ 10 ms, flat; full-history
  iSAM2 p95 in the last minute ≤ 2× the first, peak RSS < 1 GB.
- ``throughput``: the batch smoother (covariance included, every CPU) on 60 s, measured by
  :func:`bench_batch_speed.run_one`.  Target: ≤ 7.5 s wall.
- ``stance``: batch and fixed-lag with ``[stance] enabled`` against without, on the
  accuracy part's sessions, nominal and with the right heel unit occluded for 2 s
  mid-trial (RMSD over that interval).  It must not harm.

Each run is one fresh process (its peak RSS is its own), one at a time, BLAS on one
thread.  Timing figures on this shared machine are noisy: CPU time and the load average
are recorded beside wall time.  Sessions are simulated once per (preset, motion, seed,
duration) and kept in ``--cache`` for the other parts.

Writes ``scripts/results/bench_problem.json`` atomically after every run (``complete``
false until the part ends).

Usage::

    nice -n 10 .venv/bin/python scripts/bench_problem.py --parts accuracy
    nice -n 10 .venv/bin/python scripts/bench_problem.py --parts online --online-seeds 1 2
    nice -n 10 .venv/bin/python scripts/bench_problem.py --parts latency --latency-duration 300
    nice -n 10 .venv/bin/python scripts/bench_problem.py --parts throughput stance
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import datetime as dt
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

import numpy as np

from bench_common import REPO, provenance
from bench_online import _percentiles

RESULTS = Path(__file__).resolve().parent / "results"
SHARED = Path(os.environ.get("GAITSAM_SHARED_DATA", REPO.parent / "shared" / "data"))
SKIP_S = 1.0
PARTS = ("accuracy", "online", "latency", "throughput", "stance")
ALL_FAMILIES = {
    "fourier.enabled": True,
    "bracelet.variables": True,
    "camera.variables": True,
    "stance.enabled": True,
}
"""On top of the shipped defaults (markers, IMU, link, c1, knee limit, motion prior): every other family."""
STANCE_ON = {"stance.enabled": True}
OCCLUDED_UNIT = "heel_r"
TARGETS = {
    "batch_mean_angle_rmsd_deg": 2.87,
    "batch_mean_translation_rmsd_cm": 0.66,
    "online_final_within_deg": 0.1,
    "online_filtered_within_deg": 0.3,
    "fixed_lag_cpu_p95_ms": 5.0,
    "fixed_lag_cpu_p99_ms": 10.0,
    "isam2_last_over_first_minute_p95": 2.0,
    "isam2_peak_rss_mb": 1024.0,
    "batch_wall_s": 7.5,
}


# ============================================================================ one run (child process)
def _fg_fs_config() -> str:
    """The shipped fg-fs.toml, the online fg-fs's config (``--method fixed-lag --config fg-fs.toml``)."""
    with resources.as_file(resources.files("gaitsam") / "configs" / "fg-fs.toml") as path:
        return str(path)


METHODS = {
    # label: (registry method, config file, overrides)
    "batch": ("batch", None, {}),
    "fg-fs": ("fg-fs", None, {}),
    "fixed-lag": ("fixed-lag", None, {}),
    "fg-fs-online": ("fixed-lag", "fg-fs", {}),
    "batch+stance": ("batch", None, STANCE_ON),
    # Where Levenberg–Marquardt starts ([batch] start): a forward filter's trajectory.
    "batch-start-ekf-ca": ("batch", None, {"batch.start": "ekf-ca"}),
    "batch-start-ekf-fs": ("batch", None, {"batch.start": "ekf-fs"}),
    "batch-start-inverse-geometry": ("batch", None, {"batch.start": "inverse-geometry"}),
    "fixed-lag+stance": ("fixed-lag", None, STANCE_ON),
    "fixed-lag+all": ("fixed-lag", None, ALL_FAMILIES),
    "isam2+all": ("isam2", None, ALL_FAMILIES),
    **{f"fixed-lag+{field.split('.')[0]}": ("fixed-lag", None, {field: True}) for field in ALL_FAMILIES},
}


def _estimator(label: str, extra: dict | None = None):
    """``label``'s estimator; ``extra`` (``--override``) on top of its own overrides."""
    from gaitsam.estimators.registry import make_estimator

    method, config, overrides = METHODS[label]
    overrides = {**overrides, **(extra or {})}
    return make_estimator(method, _fg_fs_config() if config == "fg-fs" else config, overrides)


def _rss_mb(field: str = "VmRSS") -> float:
    """This process's resident set (``VmRSS``) or its peak (``VmHWM``), in MB."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith(field + ":"):
                return float(line.split()[1]) / 1024.0
    return float("nan")


def accuracy(t, q, session, interval: tuple[float, float] | None = None) -> dict:
    """Mean angle (deg) and translation (cm) RMSD against the truth, on the camera clock."""
    from gaitsam.gait.metrics import joint_errors

    t_ref, q_ref = session.truth.times_on_camera_clock(), session.truth.q
    skip = SKIP_S
    if interval is not None:
        keep = (t_ref >= interval[0]) & (t_ref <= interval[1])
        t_ref, q_ref, skip = t_ref[keep], q_ref[keep], 0.0
    e = joint_errors(np.asarray(t), np.asarray(q), t_ref, q_ref, skip_s=skip)
    return {
        "mean_angle_rmsd_deg": float(e["mean_angle_rmsd_deg"]),
        "mean_translation_rmsd_cm": float(e["mean_translation_rmsd_cm"]),
        "per_dof_rmsd": {name: float(v["rmsd"]) for name, v in e.items() if isinstance(v, dict)},
    }


def run_offline(folder: str, label: str, occlusion: tuple[float, float] | None, extra: dict | None = None) -> dict:
    """Estimate the session in ``folder`` with ``label`` through the pipeline (preprocessing included)."""
    from threadpoolctl import threadpool_limits

    from bench_smoother import _children_cpu, occlude
    from gaitsam import pipeline
    from gaitsam.session import Session

    session = Session.load(folder)
    if occlusion is not None:
        session = occlude(session, OCCLUDED_UNIT, *occlusion)
    load = [os.getloadavg()[0]]
    with threadpool_limits(1):
        estimator = _estimator(label, extra)
        wall, cpu, children = time.perf_counter(), time.process_time(), _children_cpu()
        traj = pipeline.estimate(session, estimator)
        wall = time.perf_counter() - wall
        cpu = time.process_time() - cpu + _children_cpu() - children
    load.append(os.getloadavg()[0])
    out = {
        "label": label,
        "method": METHODS[label][0],
        "wall_s": wall,
        "cpu_s": cpu,
        "load_average_1min": load,
        "peak_rss_mb": _rss_mb("VmHWM"),
        "nodes": len(traj),
        "accuracy": accuracy(traj.t, traj.q, session),
        "t": traj.t,
        "q": traj.q,
    }
    for key in ("start", "start_note", "start_fallback", "start_chosen"):  # where the batch started
        if key in traj.diagnostics:
            out[key] = traj.diagnostics[key]
    filtered = traj.diagnostics.get("q_filtered")
    if filtered is not None:
        out["accuracy_filtered"] = accuracy(traj.t, filtered, session)
        out["q_filtered"] = filtered
    problem = getattr(getattr(estimator, "stream_", estimator), "problem", None)
    problem = problem if problem is not None else getattr(estimator, "problem_", None)
    stance = _stance_nodes(problem)
    if stance is not None:
        out["stance_nodes"] = stance
    if occlusion is not None:
        out["occlusion"] = {"unit": OCCLUDED_UNIT, "t0": occlusion[0], "t1": occlusion[1]}
    interval = occlusion or _mid_interval(session)
    out["accuracy_interval"] = accuracy(traj.t, traj.q, session, interval)
    return out


def _stance_nodes(problem) -> int | None:
    """(node, unit) pairs the stance family found in stance, None without the family."""
    for family in getattr(problem, "families", ()):
        if family.name == "stance":
            return family.stance_nodes
    return None


def _mid_interval(session) -> tuple[float, float]:
    """The 2 s in the middle of the trial (camera clock): the occlusion interval of the stance part."""
    t = session.truth.times_on_camera_clock()
    mid = 0.5 * (t[0] + t[-1])
    return (mid - 1.0, mid + 1.0)


def _isam2_of(stream):
    be = stream._backend
    return be.getISAM2() if hasattr(be, "getISAM2") else be


def bayes_tree_census(isam) -> dict:
    """What the solver's Bayes tree holds, clique by clique (from ``ISAM2.saveGraph``).

    Each clique keeps its conditional (frontal rows × all its columns) and, to restart
    elimination there, the dense marginal factor on its separator: (separator + 1)²
    doubles, the term that grows fastest when a large variable (the Fourier coefficients)
    sits in every clique's separator.  Dimensions are read from the linearisation point.
    """
    import re

    import gtsam

    lin = isam.getLinearizationPoint()
    dims = lin.dims()  # key → tangent dimension
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "tree.dot")
        isam.saveGraph(path)
        labels = re.findall(r'label="([^"]*)"', Path(path).read_text())

    def parse(text: str) -> list[int]:
        out = []
        for token in text.replace(",", " ").split():
            m = re.fullmatch(r"([a-z])(\d+)", token.strip())
            if m:
                out.append(gtsam.symbol(m.group(1), int(m.group(2))))
        return out

    frontal, separator, with_c = [], [], 0
    for label in labels:
        f, _, sep = label.partition(":")
        fk, sk = parse(f), parse(sep)
        frontal.append(sum(dims.get(k, 0) for k in fk))
        separator.append(sum(dims.get(k, 0) for k in sk))
        with_c += any(chr(gtsam.Symbol(k).chr()) == "c" for k in sk)
    f, sep = np.asarray(frontal, dtype=float), np.asarray(separator, dtype=float)
    return {
        "cliques": len(labels),
        "cliques_with_fourier_coefficients_in_separator": with_c,
        "separator_dim_mean": float(sep.mean()) if sep.size else 0.0,
        "separator_dim_max": float(sep.max()) if sep.size else 0.0,
        "conditionals_mb": float(8e-6 * np.sum(f * (f + sep + 1))),
        "separator_factors_mb": float(8e-6 * np.sum((sep + 1) ** 2)),
        "tree_nnz_mb": 8e-6 * isam.treeNnz(),
    }


def run_latency(folder: str, label: str) -> dict:
    """Stream the session in ``folder`` through ``label``'s online form, frame by frame, as live."""
    from threadpoolctl import threadpool_limits

    from gaitsam.session import CameraFrame, Session

    session = Session.load(folder)
    data = session.input()
    frame_t, cpu_ms, rss, tree_nnz = [], [], [], []
    # A capture's estimate comes from the push that completes it (the online smoothers hold
    # a capture's first frame until its other camera's arrives): its cost is the CPU of
    # every push since the previous estimate.
    capture_ms, capture_t, since_estimate = [], [], 0.0
    next_rss = -np.inf
    load = [os.getloadavg()[0]]
    with threadpool_limits(1):
        stream = _estimator(label).online(data)
        wall, cpu = time.perf_counter(), time.process_time()
        for item in data.measurement_stream():
            c0 = time.thread_time()
            estimate = stream.push(item)
            spent = 1e3 * (time.thread_time() - c0)
            since_estimate += spent
            if estimate is not None:
                capture_ms.append(since_estimate)
                capture_t.append(float(estimate.t))
                since_estimate = 0.0
            if isinstance(item, CameraFrame):
                cpu_ms.append(spent)
                frame_t.append(item.t)
                if item.t >= next_rss:
                    rss.append((float(item.t), _rss_mb()))
                    tree_nnz.append((float(item.t), 8e-6 * _isam2_of(stream).treeNnz()))
                    next_rss = item.t + 10.0
                    load.append(os.getloadavg()[0])
        traj = stream.finish()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    load.append(os.getloadavg()[0])
    # Where the memory is at the end (outside the timed stream): the Bayes tree's share.
    census = bayes_tree_census(_isam2_of(stream))
    census["rss_mb"] = _rss_mb()
    census["nodes"] = len(traj)
    frame_t, cpu_ms = np.asarray(frame_t), np.asarray(cpu_ms)
    # The estimator's own per-update wall times (one per frame that reached the solver).
    push_ms = 1e3 * np.asarray(stream.timings_["push"])
    minutes = []
    for m0 in np.arange(frame_t[0], frame_t[-1], 60.0):
        inside = (frame_t >= m0) & (frame_t < m0 + 60.0)
        if np.count_nonzero(inside) < 100:
            continue
        minutes.append({"t0_s": float(m0 - frame_t[0]), "frames": int(inside.sum()), **_percentiles(cpu_ms[inside])})
    blocks = []  # p95 per 10 s: the growth of a trial shorter than two minutes
    for b0 in np.arange(frame_t[0], frame_t[-1], 10.0):
        inside = (frame_t >= b0) & (frame_t < b0 + 10.0)
        if np.count_nonzero(inside) >= 100:
            blocks.append(float(np.percentile(cpu_ms[inside], 95)))
    parts = {name: _percentiles(1e3 * np.asarray(v)) for name, v in stream.timings_.items() if len(v)}
    capture_t, capture_ms = np.asarray(capture_t), np.asarray(capture_ms)
    capture_minutes = [
        {"t0_s": float(m0 - frame_t[0]), "captures": int(inside.sum()), **_percentiles(capture_ms[inside])}
        for m0 in np.arange(frame_t[0], frame_t[-1], 60.0)
        if np.count_nonzero(inside := (capture_t >= m0) & (capture_t < m0 + 60.0)) >= 100
    ]
    return {
        "label": label,
        "method": METHODS[label][0],
        "overrides": METHODS[label][2],
        "duration_s": float(frame_t[-1] - frame_t[0]),
        "camera_frames": int(frame_t.size),
        "nodes": len(traj),
        "cpu_ms": _percentiles(cpu_ms),
        "cpu_ms_per_capture": _percentiles(capture_ms),
        "capture_cpu_ms_per_minute": capture_minutes,
        "captures": len(capture_ms),
        "cpu_ms_per_minute": minutes,
        "cpu_p95_ms_per_10s": blocks,
        "estimator_push_wall_ms": _percentiles(push_ms),
        "estimator_timings_wall_ms": parts,
        "stream_wall_s": wall,
        "stream_cpu_s": cpu,
        "real_time_factor": float(frame_t[-1] - frame_t[0]) / wall,
        "rss_mb_every_10s": rss,
        "tree_nnz_mb_every_10s": tree_nnz,
        "bayes_tree_at_end": census,
        "peak_rss_mb": _rss_mb("VmHWM"),
        "load_average_1min": load,
        "stance_nodes": _stance_nodes(stream.problem),
        "accuracy_final": accuracy(traj.t, traj.q, session),
        "accuracy_filtered": accuracy(traj.t, traj.diagnostics["q_filtered"], session),
    }


def _run_throughput(folder: str, seed: int, overrides: dict | None = None) -> dict:
    from bench_batch_speed import run_one

    result = run_one(folder, seed, "parallel", 0, overrides)
    del result["q"]
    return result


def _override(text: str) -> tuple[str, object]:
    """``section.field=value`` (value parsed as TOML: ``3e-3``, ``true``, ``"cauchy"``)."""
    import tomllib

    field, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected section.field=value, got {text!r}")
    return field.strip(), tomllib.loads(f"v = {value.strip()}")["v"]


# ============================================================================ sessions
def session_folder(cache: Path, preset: str, motion: str | None, seed: int, duration: float) -> str:
    """The simulated session's folder (simulated on first use, then reused by every part)."""
    from gaitsam.sim.config import load_preset
    from gaitsam.sim.simulate import Simulator

    name = f"{preset}_{Path(motion).stem if motion else 'default'}_seed{seed}_{duration:g}s"
    folder = cache / name
    if (folder / ".complete").is_file():
        return str(folder)
    config = load_preset(preset)
    if motion is not None:
        config = dataclasses.replace(config, motion=dataclasses.replace(config.motion, source=motion))
    start = time.perf_counter()
    Simulator(config, seed=seed).simulate(duration, name=name).save(folder)
    (folder / ".complete").write_text("")
    print(f"simulated {name} in {time.perf_counter() - start:.0f} s", flush=True)
    return str(folder)


def fukuchi_motions() -> list[Path]:
    return sorted((SHARED / "motion" / "fukuchi_treadmill").glob("*ang.txt"))


# ============================================================================ comparisons
def trajectory_difference(a: dict, b: dict, key: str = "q") -> dict:
    """RMS difference of run ``a``'s ``key`` from run ``b``'s trajectory (deg over the 15 angles, cm)."""
    t0 = max(a["t"][0], b["t"][0]) + SKIP_S
    t1 = min(a["t"][-1], b["t"][-1])
    t = b["t"][(b["t"] >= t0) & (b["t"] <= t1)]
    qa = np.column_stack([np.interp(t, a["t"], a[key][:, j]) for j in range(a[key].shape[1])])
    d = qa - b["q"][(b["t"] >= t0) & (b["t"] <= t1)]
    rms = np.sqrt(np.mean(d**2, axis=0))
    return {
        "mean_angle_rms_diff_deg": float(np.rad2deg(rms[3:]).mean()),
        "max_angle_rms_diff_deg": float(np.rad2deg(rms[3:]).max()),
        "mean_translation_rms_diff_cm": float(100 * rms[:3].mean()),
    }


def online_vs_batch(online: dict, batch: dict) -> dict:
    out = {}
    for name, key, acc, limit in (
        ("final", "q", "accuracy", TARGETS["online_final_within_deg"]),
        ("filtered", "q_filtered", "accuracy_filtered", TARGETS["online_filtered_within_deg"]),
    ):
        diff = online[acc]["mean_angle_rmsd_deg"] - batch["accuracy"]["mean_angle_rmsd_deg"]
        per_dof = {
            n: online[acc]["per_dof_rmsd"][n] - batch["accuracy"]["per_dof_rmsd"][n]
            for n in batch["accuracy"]["per_dof_rmsd"]
        }
        worst = max(per_dof, key=per_dof.get)
        out[name] = {
            "mean_angle_rmsd_minus_batch_deg": diff,
            "within_target": bool(abs(diff) <= limit),
            "target_deg": limit,
            "worst_dof": worst,
            "worst_dof_rmsd_minus_batch": per_dof[worst],
            "trajectory_difference": trajectory_difference(online, batch, key),
        }
    return out


def _strip(run: dict) -> dict:
    return {k: v for k, v in run.items() if k not in ("t", "q", "q_filtered")}


# ============================================================================ the JSON
class Results:
    """The benchmark's JSON: one entry per part, rewritten atomically after every run."""

    def __init__(self, path: Path, args) -> None:
        self.path = path
        self.args = args
        self.doc = json.loads(path.read_text()) if path.is_file() else {"script": "scripts/bench_problem.py"}
        self.doc.setdefault("parts", {})
        self.doc["targets"] = TARGETS

    def start(self, part: str, settings: dict) -> dict:
        entry = {
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "complete": False,
            "provenance": provenance("paper2021"),
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0]},
            "load_average_at_start": list(os.getloadavg()),
            "settings": settings,
            "runs": [],
            "summary": {},
        }
        self.doc["parts"][part] = entry
        return entry

    def part(self, name: str) -> dict:
        """Part ``name`` of this document, or else of the default JSON (when ``--out`` differs), or {}."""
        return self.part_and_source(name)[0]

    def part_and_source(self, name: str) -> tuple[dict, str | None]:
        """:meth:`part` and the file it came from (None when there is none)."""
        if name in self.doc["parts"]:
            return self.doc["parts"][name], str(self.path.name)
        default = RESULTS / "bench_problem.json"
        if default.resolve() != self.path.resolve() and default.is_file():
            part = json.loads(default.read_text()).get("parts", {}).get(name, {})
            return part, (default.name if part else None)
        return {}, None

    def write(self) -> None:
        from gaitsam.io.atomic import atomic_write_text

        atomic_write_text(self.path, json.dumps(self.doc, indent=2, default=_jsonable) + "\n")


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(type(x).__name__)


def _in_process(fn, *args) -> dict:
    """``fn(*args)`` in one fresh process: its peak RSS and imports are its own."""
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        try:
            return pool.submit(fn, *args).result()
        except Exception as e:  # a failing method must not hide the others' numbers
            return {"error": f"{type(e).__name__}: {e}"}


def _say(where: str, r: dict) -> None:
    if "error" in r:
        print(f"  {where}: ERROR {r['error']}", flush=True)
        return
    acc = r.get("accuracy") or r.get("accuracy_final") or {}
    filt = r.get("accuracy_filtered", {}).get("mean_angle_rmsd_deg")
    print(
        f"  {where}: {acc.get('mean_angle_rmsd_deg', float('nan')):.3f} deg "
        f"{acc.get('mean_translation_rmsd_cm', float('nan')):.3f} cm"
        + (f" (filtered {filt:.3f} deg)" if filt is not None else "")
        + f", wall {r.get('wall_s', r.get('stream_wall_s', float('nan'))):.1f} s"
        f", cpu {r.get('cpu_s', r.get('stream_cpu_s', float('nan'))):.1f} s, load {os.getloadavg()[0]:.1f}",
        flush=True,
    )


def _mean(rows: list[dict], *path: str) -> float:
    values = []
    for r in rows:
        for p in path:
            r = r[p]
        values.append(r)
    return float(np.mean(values))


# ============================================================================ parts
def part_accuracy(results: Results, args, cache: Path, kept: dict) -> None:
    from gaitsam.estimators.registry import make_config

    labels = args.accuracy_methods
    previous = results.doc["parts"].get("accuracy") if args.resume else None
    entry = results.start(
        "accuracy",
        {
            "preset": "paper2021",
            "seeds": args.seeds,
            "duration_s": args.duration,
            "methods": {k: list(METHODS[k][:2]) + [METHODS[k][2]] for k in labels},
            "fg_ca_config_equals_batch_config": make_config("fg-ca") == make_config("batch"),
            "override": args.override,
        },
    )
    if previous and previous["settings"]["duration_s"] == args.duration:
        # --resume: the earlier invocation's seeds that this one does not rerun stay (same sessions: seeded).
        entry["runs"] = [r for r in previous["runs"] if r["seed"] not in args.seeds]
        entry["online_vs_batch"] = [c for c in previous.get("online_vs_batch", []) if c["seed"] not in args.seeds]
        entry["settings"]["earlier_invocation"] = {
            "seeds": sorted({r["seed"] for r in entry["runs"]}),
            "methods": previous["settings"]["methods"],
            "provenance": previous["provenance"],
        }
    for seed in args.seeds:
        folder = session_folder(cache, "paper2021", None, seed, args.duration)
        for label in labels:
            r = {"seed": seed, "label": label, **_in_process(run_offline, folder, label, None, args.override)}
            _say(f"seed {seed} {label}", r)
            kept[("paper2021", None, seed, label)] = r
            entry["runs"].append(_strip(r))
            results.write()
        for online, batch in (("fixed-lag", "batch"), ("fg-fs-online", "fg-fs")):
            if online not in labels or batch not in labels:
                continue
            a, b = kept[("paper2021", None, seed, online)], kept[("paper2021", None, seed, batch)]
            if "error" not in a and "error" not in b:
                entry.setdefault("online_vs_batch", []).append(
                    {"seed": seed, "online": online, "batch": batch, **online_vs_batch(a, b)}
                )
    # Seeds of an earlier invocation whose comparison was not written: the RMSD differences from their runs.
    compared = {(c["seed"], c["online"]) for c in entry.get("online_vs_batch", [])}
    by_run = {(r["seed"], r["label"]): r for r in entry["runs"] if "error" not in r}
    for (seed, label), r in sorted(by_run.items()):
        batch = {"fixed-lag": "batch", "fg-fs-online": "fg-fs"}.get(label)
        if batch is None or (seed, label) in compared or (seed, batch) not in by_run:
            continue
        b = by_run[(seed, batch)]["accuracy"]["mean_angle_rmsd_deg"]
        row = {"seed": seed, "online": label, "batch": batch, "trajectories": "not kept (earlier invocation)"}
        for name, acc, limit in (
            ("final", "accuracy", TARGETS["online_final_within_deg"]),
            ("filtered", "accuracy_filtered", TARGETS["online_filtered_within_deg"]),
        ):
            diff = r[acc]["mean_angle_rmsd_deg"] - b
            row[name] = {"mean_angle_rmsd_minus_batch_deg": diff, "within_target": bool(abs(diff) <= limit)}
        entry.setdefault("online_vs_batch", []).append(row)
    summary = {}
    for label in dict.fromkeys([r["label"] for r in entry["runs"]]):
        rows = [r for r in entry["runs"] if r["label"] == label and "error" not in r]
        if rows:
            summary[label] = {
                "seeds": [r["seed"] for r in rows],
                "mean_angle_rmsd_deg": _mean(rows, "accuracy", "mean_angle_rmsd_deg"),
                "mean_translation_rmsd_cm": _mean(rows, "accuracy", "mean_translation_rmsd_cm"),
                "wall_s": _mean(rows, "wall_s"),
                "cpu_s": _mean(rows, "cpu_s"),
            }
            if "accuracy_filtered" in rows[0]:
                summary[label]["filtered_mean_angle_rmsd_deg"] = _mean(rows, "accuracy_filtered", "mean_angle_rmsd_deg")
    if "batch" in summary:
        summary["targets"] = {
            "batch_angle_met": summary["batch"]["mean_angle_rmsd_deg"] <= TARGETS["batch_mean_angle_rmsd_deg"],
            "batch_translation_met": summary["batch"]["mean_translation_rmsd_cm"]
            <= TARGETS["batch_mean_translation_rmsd_cm"],
        }
    entry["summary"] = summary
    entry["complete"] = True
    results.write()


def part_online(results: Results, args, cache: Path, kept: dict) -> None:
    sessions = [("hard", None, s) for s in args.online_seeds]
    motions = [m for m in fukuchi_motions() if args.motions is None or m.name in args.motions]
    sessions += [("paper2021", str(m), s) for m in motions for s in args.motion_seeds]
    previous = results.doc["parts"].get("online") if args.resume else None
    entry = results.start(
        "online",
        {
            "duration_s": args.online_duration or args.duration,
            "sessions": [[p, Path(m).name if m else None, s] for p, m, s in sessions],
            "motions_folder": str(SHARED / "motion" / "fukuchi_treadmill"),
            "motions_found": len(motions),
            "note": "the paper2021 preset's own motion is WBDS01walkT05ang.txt; the paper2021 seeds' comparisons "
            "are the accuracy part's (online_vs_batch there), counted in this part's summary",
        },
    )
    comparisons = []
    duration = args.online_duration or args.duration
    if previous:
        # --resume: the earlier invocation's sessions that this one does not rerun stay.
        rerun = {(p, m and Path(m).name, s) for p, m, s in sessions}
        comparisons = [
            {"duration_s": previous["settings"]["duration_s"], **c}
            for c in previous.get("comparisons", [])
            if (c["preset"], c["motion"], c["seed"]) not in rerun
        ]
        entry["runs"] = [r for r in previous["runs"] if (r["preset"], r["motion"], r["seed"]) not in rerun]
        entry["settings"]["earlier_invocation"] = {
            "sessions": [[c["preset"], c["motion"], c["seed"], c["duration_s"]] for c in comparisons],
            "provenance": previous["provenance"],
        }
    for preset, motion, seed in sessions:
        folder = session_folder(cache, preset, motion, seed, duration)
        pair = {}
        for label in ("batch", "fixed-lag"):
            key = (preset, motion, seed, label)
            if key not in kept:
                kept[key] = {"seed": seed, "label": label, **_in_process(run_offline, folder, label, None)}
                entry["runs"].append({"preset": preset, "motion": motion and Path(motion).name, **_strip(kept[key])})
                _say(f"{preset} {motion and Path(motion).name} seed {seed} {label}", kept[key])
            pair[label] = kept[key]
        if all("error" not in r for r in pair.values()):
            c = {
                "duration_s": duration,
                "preset": preset,
                "motion": motion and Path(motion).name,
                "seed": seed,
                "batch_mean_angle_rmsd_deg": pair["batch"]["accuracy"]["mean_angle_rmsd_deg"],
                "fixed_lag_mean_angle_rmsd_deg": pair["fixed-lag"]["accuracy"]["mean_angle_rmsd_deg"],
                "fixed_lag_filtered_mean_angle_rmsd_deg": pair["fixed-lag"]["accuracy_filtered"]["mean_angle_rmsd_deg"],
                **online_vs_batch(pair["fixed-lag"], pair["batch"]),
            }
            comparisons.append(c)
            print(
                f"    final - batch {c['final']['mean_angle_rmsd_minus_batch_deg']:+.3f} deg, "
                f"filtered - batch {c['filtered']['mean_angle_rmsd_minus_batch_deg']:+.3f} deg",
                flush=True,
            )
        entry["comparisons"] = comparisons
        results.write()
    accuracy_part, source = results.part_and_source("accuracy")
    paper = [
        {"preset": "paper2021", "motion": None, **c}
        for c in accuracy_part.get("online_vs_batch", [])
        if c["online"] == "fixed-lag"
    ]
    comparisons = paper + comparisons
    entry["summary"] = {
        "paper2021_seeds_from_accuracy_part": [c["seed"] for c in paper],
        # Another file's accuracy part may be older than this run: say which, and from what commit.
        "paper2021_accuracy_part_from": {
            "file": source,
            "created": accuracy_part.get("created"),
            "commit": accuracy_part.get("provenance", {}).get("commit"),
        },
        "final_within_0.1_deg_everywhere": all(c["final"]["within_target"] for c in comparisons),
        "filtered_within_0.3_deg_everywhere": all(c["filtered"]["within_target"] for c in comparisons),
        "final_worst_minus_batch_deg": max(
            (c["final"]["mean_angle_rmsd_minus_batch_deg"] for c in comparisons), default=None
        ),
        "filtered_worst_minus_batch_deg": max(
            (c["filtered"]["mean_angle_rmsd_minus_batch_deg"] for c in comparisons), default=None
        ),
        "failing": [
            [c["preset"], c["motion"], c["seed"]]
            for c in comparisons
            if not (c["final"]["within_target"] and c["filtered"]["within_target"])
        ],
    }
    entry["complete"] = True
    results.write()


def part_latency(results: Results, args, cache: Path, kept: dict) -> None:
    runs = [("fixed-lag", args.default_latency_duration)] if args.default_latency_duration > 0 else []
    # What each family adds to the shipped fixed-lag's cost, one at a time.
    runs += [(f"fixed-lag+{field.split('.')[0]}", args.breakdown_duration) for field in ALL_FAMILIES]
    runs += [("fixed-lag+all", args.latency_duration), ("isam2+all", args.isam2_duration)]
    runs = [(label, duration) for label, duration in runs if duration > 0]
    previous = results.doc["parts"].get("latency") if args.resume else None
    entry = results.start(
        "latency",
        {"preset": "paper2021", "seed": args.seeds[0], "families_added_to_defaults": ALL_FAMILIES, "runs": runs},
    )
    if previous:
        # --resume: the earlier invocation's trials of other labels stay.
        entry["runs"] = [r for r in previous["runs"] if r.get("label") not in {label for label, _ in runs}]
        entry["settings"]["earlier_invocation"] = {
            "labels": [r.get("label") for r in entry["runs"]],
            "provenance": previous["provenance"],
        }
    for label, duration in runs:
        folder = session_folder(cache, "paper2021", None, args.seeds[0], duration)
        r = {"label": label, **_in_process(run_latency, folder, label)}
        entry["runs"].append(r)
        results.write()
        if "error" in r:
            _say(label, r)
            continue
        print(
            f"  {label} {duration:g} s: cpu per frame p95 {r['cpu_ms']['p95']:.2f} p99 {r['cpu_ms']['p99']:.2f} ms, "
            f"per capture p95 {r['cpu_ms_per_capture']['p95']:.2f} p99 {r['cpu_ms_per_capture']['p99']:.2f} ms, per minute p95 "
            + " ".join(f"{m['p95']:.2f}" for m in r["cpu_ms_per_minute"])
            + f", peak RSS {r['peak_rss_mb']:.0f} MB, load {r['load_average_1min'][-1]:.1f}",
            flush=True,
        )
    summary = {}
    for r in entry["runs"]:
        if "error" in r:
            continue
        minutes = r["cpu_ms_per_minute"]
        s = {
            "duration_s": r["duration_s"],
            "cpu_p95_ms": r["cpu_ms"]["p95"],
            "cpu_p99_ms": r["cpu_ms"]["p99"],
            "capture_cpu_p95_ms": r.get("cpu_ms_per_capture", {}).get("p95"),
            "capture_cpu_p99_ms": r.get("cpu_ms_per_capture", {}).get("p99"),
            "minute_p95_ms": [m["p95"] for m in minutes],
            "last_over_first_minute_p95": minutes[-1]["p95"] / minutes[0]["p95"] if len(minutes) > 1 else None,
            "p95_per_10s_ms": r.get("cpu_p95_ms_per_10s"),
            # The first 10 s hold the start-up; growth is read from the second block on.
            "last_over_second_10s_p95": (
                r["cpu_p95_ms_per_10s"][-1] / r["cpu_p95_ms_per_10s"][1]
                if len(r.get("cpu_p95_ms_per_10s", [])) > 2
                else None
            ),
            "peak_rss_mb": r["peak_rss_mb"],
        }
        if not r["label"].startswith("fixed-lag") and r.get("rss_mb_every_10s") and r.get("bayes_tree_at_end"):
            tree = r["bayes_tree_at_end"]
            s["rss_growth_kb_per_node"] = 1e3 * (tree["rss_mb"] - r["rss_mb_every_10s"][0][1]) / tree["nodes"]
            s["separator_factors_kb_per_node"] = 1e3 * tree["separator_factors_mb"] / tree["nodes"]
            s["conditionals_kb_per_node"] = 1e3 * tree["conditionals_mb"] / tree["nodes"]
        s["families"] = r["overrides"]
        if r["label"].startswith("fixed-lag"):
            # Judged per capture where the run has it: a held frame's push costs nothing,
            # so per camera frame the p95 would be the captures' p90.
            p95 = s["capture_cpu_p95_ms"] if s["capture_cpu_p95_ms"] is not None else s["cpu_p95_ms"]
            p99 = s["capture_cpu_p99_ms"] if s["capture_cpu_p99_ms"] is not None else s["cpu_p99_ms"]
            s["p95_met"] = p95 <= TARGETS["fixed_lag_cpu_p95_ms"]
            s["p99_met"] = p99 <= TARGETS["fixed_lag_cpu_p99_ms"]
        else:
            growth = s["last_over_first_minute_p95"]
            s["growth_met"] = None if growth is None else growth <= TARGETS["isam2_last_over_first_minute_p95"]
            s["memory_met"] = s["peak_rss_mb"] < TARGETS["isam2_peak_rss_mb"]
        summary[r["label"]] = s
    entry["summary"] = summary
    entry["complete"] = True
    results.write()


def part_throughput(results: Results, args, cache: Path, kept: dict) -> None:
    entry = results.start(
        "throughput",
        {
            "preset": "paper2021",
            "seeds": args.seeds,
            "duration_s": args.duration,
            "method": "batch, every CPU",
            "overrides": args.throughput_overrides,
        },
    )
    for seed in args.seeds:
        folder = session_folder(cache, "paper2021", None, seed, args.duration)
        r = _in_process(_run_throughput, folder, seed, args.throughput_overrides)
        entry["runs"].append(r)
        results.write()
        if "error" not in r:
            print(
                f"  seed {seed}: wall {r['wall_s']:.1f} s, cpu {r['cpu_s']:.1f} s "
                f"(cov {r['cpu_by_stage_s']['covariance']:.1f}), unloaded projection "
                f"{r['projected_unloaded_wall_s']:.1f} s, load {r['load_average_1min_after']:.1f}",
                flush=True,
            )
    rows = [r for r in entry["runs"] if "error" not in r]
    if rows:
        entry["summary"] = {
            "wall_s_mean": _mean(rows, "wall_s"),
            "wall_s_max": float(max(r["wall_s"] for r in rows)),
            "cpu_s_mean": _mean(rows, "cpu_s"),
            "mean_angle_rmsd_deg_mean": _mean(rows, "mean_angle_rmsd_deg"),
            "iterations": [r["iterations"] for r in rows],
            "projected_unloaded_wall_s_max": float(max(r["projected_unloaded_wall_s"] for r in rows)),
            "load_average_max": float(max(r["load_average_1min_after"] for r in rows)),
            "covariance_finite_everywhere": all(r["covariance_finite"] for r in rows),
            "wall_met_every_seed": all(r["wall_s"] <= TARGETS["batch_wall_s"] for r in rows),
        }
    entry["complete"] = True
    results.write()


def stance_census(folder: str) -> dict:
    """How often the stance detector fires on the session's heel units, and how often the truth is in stance.

    The detector (:func:`gaitsam.factors.stance.in_stance`, the shipped ``[stance]``
    settings) is evaluated at every camera frame; the truth's heel-unit velocity (finite
    differences of its forward kinematics) is compared with the belt's, and its angular
    rate with the detector's threshold: a session whose true heels never rest gives the
    family nothing to do, whatever its detector.
    """
    import pinocchio as pin
    from gaitsam.factors.stance import StanceConfig, in_stance

    from gaitsam.model import LowerLimbModel
    from gaitsam.session import Session

    session = Session.load(folder)
    config = StanceConfig(enabled=True)
    frames = np.unique(session.markers.t)
    truth = session.truth
    model = LowerLimbModel(truth.subject)
    t_true = truth.times_on_camera_clock()
    belt = np.array([-(session.belt_speed or 0.0), 0.0, 0.0])
    out = {"belt_speed_mps": session.belt_speed, "camera_frames": int(frames.size), "units": {}}
    for unit in config.units:
        imu = session.imu[unit]
        t_imu = imu.t + float(session.imu_to_camera_offset or 0.0)
        hits = 0
        for t in frames:
            inside = (t_imu >= t - config.window_s) & (t_imu <= t)
            hits += in_stance(imu.acc[inside], imu.gyro[inside], config)
        fid = model.frame_id(f"{unit}_imu")
        position, rotation = [], []
        for q in truth.q:
            pin.framesForwardKinematics(model.model, model.data, model.to_pin(q))
            position.append(model.data.oMf[fid].translation.copy())
            rotation.append(model.data.oMf[fid].rotation.copy())
        dt = np.diff(t_true)
        velocity = np.diff(np.asarray(position), axis=0) / dt[:, None]
        rate = np.array([np.linalg.norm(pin.log3(rotation[i].T @ rotation[i + 1])) for i in range(len(dt))]) / dt
        off_belt = np.linalg.norm(velocity - belt, axis=1)
        out["units"][unit] = {
            "detected_fraction_of_frames": hits / frames.size,
            "gyro_norm_min_rad_s": float(np.linalg.norm(imu.gyro, axis=1).min()),
            "true_angular_rate_min_rad_s": float(rate.min()),
            "true_angular_rate_p10_rad_s": float(np.percentile(rate, 10)),
            "true_velocity_minus_belt_min_mps": float(off_belt.min()),
            "true_velocity_minus_belt_p10_mps": float(np.percentile(off_belt, 10)),
            "true_fraction_within_2_sigma_of_belt": float(np.mean(off_belt < 2 * config.velocity_sigma_mps)),
        }
    return out


def part_stance(results: Results, args, cache: Path, kept: dict) -> None:
    entry = results.start(
        "stance",
        {
            "preset": "paper2021",
            "seeds": args.seeds,
            "methods": args.stance_methods,
            "occlusion_seeds": args.stance_occlusion_seeds,
            "duration_s": args.duration,
            "occluded_unit": OCCLUDED_UNIT,
            "note": "the stance-off nominal runs are the accuracy part's when it ran with the same seeds and duration",
        },
    )
    accuracy_part = results.part("accuracy")
    earlier = {}
    if accuracy_part.get("settings", {}).get("duration_s") == args.duration:
        earlier = {(r["seed"], r["label"]): r for r in accuracy_part.get("runs", []) if "error" not in r}
    rows = []
    for seed in args.seeds:
        folder = session_folder(cache, "paper2021", None, seed, args.duration)
        census = {"seed": seed, **stance_census(folder)}
        entry.setdefault("census", []).append(census)
        print(
            f"  seed {seed} stance detected in "
            + ", ".join(f"{u} {100 * c['detected_fraction_of_frames']:.1f} %" for u, c in census["units"].items())
            + " of frames",
            flush=True,
        )
        variants = [None] + (["occlusion"] if seed in args.stance_occlusion_seeds else [])
        for variant in variants:
            for off in args.stance_methods:
                on = f"{off}+stance"
                got = {}
                for label in (off, on):
                    key = ("paper2021", None, seed, label, variant)
                    if variant is None and ("paper2021", None, seed, label) in kept:
                        got[label] = kept[("paper2021", None, seed, label)]
                    elif variant is None and (seed, label) in earlier:
                        got[label] = earlier[(seed, label)]
                    else:
                        if key not in kept:
                            from gaitsam.session import Session

                            interval = _mid_interval(Session.load(folder)) if variant else None
                            kept[key] = {
                                "seed": seed,
                                "label": label,
                                **_in_process(run_offline, folder, label, interval),
                            }
                            entry["runs"].append({"variant": variant or "nominal", **_strip(kept[key])})
                            _say(f"seed {seed} {variant or 'nominal'} {label}", kept[key])
                        got[label] = kept[key]
                if any("error" in r for r in got.values()):
                    continue
                row = {"seed": seed, "variant": variant or "nominal", "method": off}
                for what in ("accuracy", "accuracy_interval"):
                    row[what + "_on_minus_off_deg"] = (
                        got[on][what]["mean_angle_rmsd_deg"] - got[off][what]["mean_angle_rmsd_deg"]
                    )
                row["translation_on_minus_off_cm"] = (
                    got[on]["accuracy"]["mean_translation_rmsd_cm"] - got[off]["accuracy"]["mean_translation_rmsd_cm"]
                )
                row["off_mean_angle_rmsd_deg"] = got[off]["accuracy"]["mean_angle_rmsd_deg"]
                row["on_mean_angle_rmsd_deg"] = got[on]["accuracy"]["mean_angle_rmsd_deg"]
                row["stance_nodes"] = got[on].get("stance_nodes")
                rows.append(row)
                entry["comparisons"] = rows
                results.write()
    summary = {
        "detected_fraction_of_frames_max": float(
            max(u["detected_fraction_of_frames"] for c in entry["census"] for u in c["units"].values())
        ),
        "true_fraction_within_2_sigma_of_belt_max": float(
            max(u["true_fraction_within_2_sigma_of_belt"] for c in entry["census"] for u in c["units"].values())
        ),
    }
    for off in args.stance_methods:
        for variant in ("nominal", "occlusion"):
            sel = [r for r in rows if r["method"] == off and r["variant"] == variant]
            if sel:
                summary[f"{off} {variant}"] = {
                    "seeds": [r["seed"] for r in sel],
                    "on_minus_off_mean_angle_rmsd_deg": _mean(sel, "accuracy_on_minus_off_deg"),
                    "on_minus_off_interval_rmsd_deg": _mean(sel, "accuracy_interval_on_minus_off_deg"),
                    "on_minus_off_translation_cm": _mean(sel, "translation_on_minus_off_cm"),
                    "worst_seed_on_minus_off_deg": float(max(r["accuracy_on_minus_off_deg"] for r in sel)),
                    "stance_nodes": [r["stance_nodes"] for r in sel],
                }
    entry["summary"] = summary
    entry["complete"] = True
    results.write()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--duration", type=float, default=60.0, help="session length (s)")
    parser.add_argument(
        "--accuracy-methods", nargs="+", default=["batch", "fg-fs", "fixed-lag", "fg-fs-online"], choices=list(METHODS)
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the JSON's accuracy seeds, online sessions and latency trials that this invocation does not rerun",
    )
    parser.add_argument("--online-seeds", type=int, nargs="*", default=[1, 2, 3, 4, 5], help="hard preset seeds")
    parser.add_argument("--motions", nargs="*", default=None, help="Fukuchi file names (default: every one)")
    parser.add_argument("--motion-seeds", type=int, nargs="*", default=[1], help="seeds of each Fukuchi motion")
    parser.add_argument("--latency-duration", type=float, default=300.0, help="fixed-lag latency trial (s)")
    parser.add_argument(
        "--default-latency-duration", type=float, default=60.0, help="fixed-lag, shipped config (s; 0: skip)"
    )
    parser.add_argument(
        "--breakdown-duration", type=float, default=0.0, help="fixed-lag plus one family at a time (s; 0: skip)"
    )
    parser.add_argument("--isam2-duration", type=float, default=300.0, help="full-history iSAM2 trial (s)")
    parser.add_argument("--stance-methods", nargs="+", default=["batch"], choices=["batch", "fixed-lag"])
    parser.add_argument("--stance-occlusion-seeds", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    parser.add_argument(
        "--online-duration", type=float, default=None, help="hard and motion sessions (default --duration)"
    )
    parser.add_argument(
        "--throughput-overrides",
        type=_override,
        nargs="*",
        default=[],
        help="config overrides of the throughput part's batch smoother, e.g. batch.relative_tolerance=3e-3",
    )
    parser.add_argument(
        "--override",
        type=_override,
        nargs="*",
        default=[],
        help="config overrides of every accuracy-part method, e.g. mean_angle.subject_mean=true",
    )
    parser.add_argument("--cache", type=Path, default=None, help="simulated sessions kept here (default: a temp dir)")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_problem.json")
    args = parser.parse_args(argv)
    args.throughput_overrides = dict(args.throughput_overrides)
    args.override = dict(args.override)

    results = Results(args.out, args)
    kept: dict = {}  # runs of this invocation, by (preset, motion, seed, label[, variant]), shared by the parts
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        for part in PARTS:
            if part in args.parts:
                print(f"== {part}", flush=True)
                globals()[f"part_{part}"](results, args, cache, kept)
                print(json.dumps(results.doc["parts"][part]["summary"], indent=2, default=_jsonable), flush=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
