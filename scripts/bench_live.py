"""Benchmark of the live chain (issue 17): replayed sessions through ``gaitsam live`` over loopback LSL.

Stages (each writes into the JSON, ``scripts/results/bench_live.json`` by default):

``prepare``
    Simulated ``paper2021`` sessions with the two cameras at 1280×720 (focal length
    scaled with the width: the preset's field of view) and their rendered videos
    (``gaitsam.sim.video``), cached in ``--work``.
``profile``
    Where the CPU goes, each part alone in this process: decoding a 720p MJPG frame,
    detecting the bracelets in it (ROI tracking, as the live workers do), and one
    fixed-lag smoother step per camera frame; and the CPU the live chain would need per
    second of walking (two 60 Hz cameras).
``run``
    ``gaitsam replay`` (IMU streams and frame triggers at real-time pace), ``gaitsam
    live`` (fixed-lag smoother, camera workers in processes) and an LSL recorder
    subscribed to the published estimates, three processes on a loopback LSL
    configuration.  Reported: the live loop's latency from capture to publication
    (p50/p95/p99, per 30 s block, and per stage), what the recorder received, every
    stream's counts (received, estimated, late, skipped), CPU time of each process
    (``os.wait4``), load average; then the offline fixed-lag smoother on the recorded
    session (``online`` replay of the same files) against the live estimates, and both
    against the truth of the replayed session.

Run the heavy stages one at a time, niced, on a machine as quiet as possible: the live
chain needs its two cores.  Usage::

    python scripts/bench_live.py prepare --seeds 1 --duration 310
    python scripts/bench_live.py profile --seed 1
    python scripts/bench_live.py run --seed 1 --duration 300
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "scripts" / "results" / "bench_live.json"
WORK = Path("/tmp/gaitsam-bench-live")
IMAGE_SIZE = (1280, 720)
SKIP_S = 1.0
GAITSAM = [sys.executable, "-c", "import sys; from gaitsam.cli import main; sys.exit(main(sys.argv[1:]))"]


# ============================================================================ prepare
def preset_720p():
    """paper2021 with 1280×720 cameras (same field of view)."""
    from gaitsam.sim import load_preset

    config = load_preset("paper2021")
    cameras = []
    for camera in config.cameras:
        scale = IMAGE_SIZE[0] / camera.image_size[0]
        cameras.append(dataclasses.replace(camera, image_size=IMAGE_SIZE, focal_px=camera.focal_px * scale))
    return dataclasses.replace(config, cameras=cameras)


def session_folder(work: Path, seed: int, duration: float) -> Path:
    return work / f"paper2021_720p_seed{seed}_{duration:g}s"


def prepare_session(work: Path, seed: int, duration: float) -> Path:
    """The simulated session of ``seed`` with its videos (cached: reused when complete)."""
    from gaitsam.sim.simulate import Simulator
    from gaitsam.sim.video import VIDEOS_FOLDER, write_session_videos

    folder = session_folder(work, seed, duration)
    if (folder / VIDEOS_FOLDER).is_dir() and (folder / "session.toml").is_file():
        return folder
    simulator = Simulator(preset_720p(), seed=seed)
    session = simulator.simulate(duration, name=folder.name)
    session.save(folder)
    start = time.perf_counter()
    write_session_videos(simulator, session, folder)
    print(f"{folder}: videos rendered in {time.perf_counter() - start:.0f} s", flush=True)
    return folder


def find_session(work: Path, seed: int) -> Path:
    found = sorted(work.glob(f"paper2021_720p_seed{seed}_*s"), key=lambda p: -float(p.name.rsplit("_", 1)[1][:-1]))
    if not found:
        sys.exit(f"no prepared session for seed {seed} in {work}; run the prepare stage first")
    return found[0]


# ============================================================================ helpers
def machine() -> dict:
    def git(*cmd):
        try:
            return subprocess.run(["git", *cmd], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    import cv2

    import gaitsam

    source = Path(gaitsam.__file__).resolve().parent
    return {
        "commit": git("rev-parse", "HEAD"),
        "gaitsam_source": str(source),  # another checkout's, when PYTHONPATH points there (a before/after pair)
        "dirty": bool(git("status", "--short", "src")),
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "opencv": cv2.__version__,
        "load_average": list(os.getloadavg()),
        "date": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
    }


def percentiles(ms) -> dict:
    x = np.asarray(ms, dtype=float)
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "p50": float(np.percentile(x, 50)),
        "p95": float(np.percentile(x, 95)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }


def write_result(path: Path, stage: str, result: dict) -> None:
    from gaitsam.io.atomic import atomic_write_text

    data = json.loads(path.read_text()) if path.is_file() else {"benchmark": "live chain over loopback LSL (issue 17)"}
    data[stage] = result
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
    print(f"wrote {stage} to {path}")


def rmsd_deg(a: np.ndarray, b: np.ndarray) -> dict:
    from gaitsam.conventions import COORDINATE_NAMES, ROTATION_INDICES, TRANSLATION_INDICES

    r = np.sqrt(np.mean((a - b) ** 2, axis=0))
    return {
        "mean_angle_deg": float(np.rad2deg(r[ROTATION_INDICES]).mean()),
        "max_angle_deg": float(np.rad2deg(r[ROTATION_INDICES]).max()),
        "mean_translation_cm": float(100 * r[TRANSLATION_INDICES].mean()),
        "per_dof": {
            n: float(np.rad2deg(r[i]) if i in ROTATION_INDICES else 100 * r[i]) for i, n in enumerate(COORDINATE_NAMES)
        },
    }


# ============================================================================ profile
def profile(session: Path, frames: int, opencv_threads: int | None = 1) -> dict:
    """CPU per camera frame of decoding, detection, fusion, recording and the fixed-lag smoother, each alone.

    ``opencv_threads`` as the live camera workers set it (None: OpenCV's default pool).
    """
    import cv2
    from threadpoolctl import threadpool_limits

    from gaitsam.live.capture import _VideoFile
    from gaitsam.live.recorder import format_imu_row, format_marker_rows
    from gaitsam.session import Session
    from gaitsam.vision.camera import Camera
    from gaitsam.vision.detect import BraceletMap
    from gaitsam.vision.fusion import MarkerStreamFusion

    if opencv_threads is not None:
        cv2.setNumThreads(opencv_threads)
    s = Session.load(session)
    videos = session / "videos"
    bracelets = BraceletMap.from_subject(s.subject)
    out: dict = {"frames_per_camera": frames, "opencv_threads": cv2.getNumThreads(), "cameras": {}}
    with threadpool_limits(limits=1):
        for name in s.cameras:
            camera = Camera.load(videos / f"{name}.yml", name=name)
            video = _VideoFile(videos / f"{name}.avi")
            images = []
            c0 = time.process_time()
            for _ in range(frames):
                image = video.read()
                if image is None:
                    break
                images.append(image)
            decode = (time.process_time() - c0) / len(images)
            video.close()
            detector = bracelets.detector(camera, roi_tracking=True)
            detect = fuse = record = 0.0
            rows = 0
            for k, image in enumerate(images):
                c0 = time.process_time()
                detector.detect(image)
                c1 = time.process_time()
                fusion = MarkerStreamFusion(bracelets).add(camera, k, 0.0, detector.detections_)
                observations = fusion.to_observations()
                c2 = time.process_time()
                format_marker_rows(observations)
                c3 = time.process_time()
                detect, fuse, record = detect + c1 - c0, fuse + c2 - c1, record + c3 - c2
                rows += len(fusion.rows_)
            n = len(images)
            out["cameras"][name] = {
                "decode_cpu_ms": 1e3 * decode,
                "detect_cpu_ms": 1e3 * detect / n,
                "fusion_cpu_ms": 1e3 * fuse / n,
                "record_rows_cpu_ms": 1e3 * record / n,
                "markers_per_frame": rows / n,
                "luma_decoding": video._pending is None,
            }
        sample = next(iter(s.imu.values()))
        c0 = time.process_time()
        for i in range(min(3000, sample.t.size)):
            format_imu_row(sample.t[i], sample.acc[i], sample.gyro[i])
        out["record_imu_row_cpu_ms"] = 1e3 * (time.process_time() - c0) / min(3000, sample.t.size)
    # The fixed-lag smoother, one push per measurement of the first 30 s, as the live loop does: as
    # published (with the standard deviations), without them, and with the two cameras' frames merged
    # into one node (they are 4 ms apart: a looser nodes.merge_tolerance_s).
    from gaitsam.live.estimation import LiveEstimator

    variants = {
        "as_published": (None, True),
        "without_std": (None, False),
        "cameras_merged": ({"online.filtered_std": True, "nodes.merge_tolerance_s": 0.009}, True),
    }
    out["fixed_lag"] = {}
    for label, (overrides, std) in variants.items():
        estimator = LiveEstimator("fixed-lag", None, overrides, s, filtered_std=std)
        t_end = s.markers.t.min() + 30.0
        push_cpu, n_frames, imu_cpu, n_imu, n_nodes = 0.0, 0, 0.0, 0, 0
        for m in s.measurement_stream():
            if m.t > t_end:
                break
            c0 = time.process_time()
            estimator.push(m)
            spent = time.process_time() - c0
            if hasattr(m, "observations"):
                push_cpu, n_frames = push_cpu + spent, n_frames + 1
            else:
                imu_cpu, n_imu = imu_cpu + spent, n_imu + 1
        n_nodes = len(estimator.finish().t)
        out["fixed_lag"][label] = {
            "cpu_ms_per_frame": 1e3 * push_cpu / n_frames,
            "cpu_ms_per_imu_sample": 1e3 * imu_cpu / n_imu,
            "nodes_per_frame": n_nodes / n_frames,
        }
    out["fixed_lag_cpu_ms_per_frame"] = out["fixed_lag"]["as_published"]["cpu_ms_per_frame"]
    out["fixed_lag_cpu_ms_per_imu_sample"] = out["fixed_lag"]["as_published"]["cpu_ms_per_imu_sample"]
    cams = out["cameras"].values()
    vision = sum(60.0 * (c["decode_cpu_ms"] + c["detect_cpu_ms"] + c["fusion_cpu_ms"]) for c in cams) / 1e3
    smoother = 120.0 * out["fixed_lag_cpu_ms_per_frame"] / 1e3 + 300.0 * out["fixed_lag_cpu_ms_per_imu_sample"] / 1e3
    recording = (sum(60.0 * c["record_rows_cpu_ms"] for c in cams) + 300.0 * out["record_imu_row_cpu_ms"]) / 1e3
    std = 120.0 * (
        out["fixed_lag"]["as_published"]["cpu_ms_per_frame"] - out["fixed_lag"]["without_std"]["cpu_ms_per_frame"]
    )
    out["cores_needed"] = {
        "vision_two_60hz_cameras": vision,
        "fixed_lag_120_frames_and_300_imu_samples_per_s": smoother,
        "of_which_filtered_std": std / 1e3,
        "recording_rows": recording,
        "total_without_transport_and_recording": vision + smoother,
        "total_without_transport": vision + smoother + recording,
        "available": os.cpu_count(),
    }
    return out


# ============================================================================ run
RECORDER = textwrap.dedent(
    """
    import json, sys, numpy as np, pylsl
    out = {}
    inlets = {}
    for name in ("gaitsam_coordinates", "gaitsam_coordinates_smoothed"):
        info = pylsl.resolve_byprop("name", name, 1, 300.0)[0]
        inlets[name] = pylsl.StreamInlet(info, max_buflen=600)
        inlets[name].open_stream(60.0)
    data = {n: ([], [], []) for n in inlets}
    silent_since = None
    started = False
    while True:
        got = False
        for name, inlet in inlets.items():
            samples, stamps = inlet.pull_chunk(timeout=0.0, max_samples=1024)
            now = pylsl.local_clock()
            if stamps:
                got = started = True
                data[name][0].extend(stamps); data[name][1].extend([now] * len(stamps)); data[name][2].extend(samples)
        if got:
            silent_since = None
        else:
            silent_since = silent_since or pylsl.local_clock()
            if started and pylsl.local_clock() - silent_since > 10.0:
                break
            pylsl.local_clock()
            import time; time.sleep(0.002)
    np.savez(sys.argv[1], **{f"{k}__{part}": np.asarray(v[i]) for k, v in data.items() for i, part in enumerate(("t", "received", "values"))})
    """
)


def _wait(process: subprocess.Popen, timeout: float) -> tuple[int, dict]:
    """Wait for a child; its exit code and its CPU time (with its own waited-for children)."""
    deadline = time.monotonic() + timeout
    while True:
        pid, status, usage = os.wait4(process.pid, os.WNOHANG)
        if pid:
            process.returncode = os.waitstatus_to_exitcode(status)
            return process.returncode, {"user_s": usage.ru_utime, "system_s": usage.ru_stime}
        if time.monotonic() > deadline:
            process.kill()
            raise TimeoutError(f"{process.args[:4]} did not end within {timeout:.0f} s")
        time.sleep(0.2)


def run(
    session: Path, duration: float, work: Path, *, keep: bool, overrides: dict | None = None, record_calls: bool = False
) -> dict:
    from gaitsam.live.lsl import decode_estimate
    from gaitsam.session import Session

    tmp = Path(tempfile.mkdtemp(prefix="bench_live_", dir=work))
    lab = tmp / "lab.toml"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    load_before = list(os.getloadavg())
    replay = subprocess.Popen(
        [*GAITSAM, "replay", str(session), "--lab-config", str(lab), "--loopback", "--live-out", str(tmp / "live"),
         "--log", str(tmp / "replay.json"), "--wait", "120", "--duration", str(duration + 2.0)],
        stdout=open(tmp / "replay.log", "w"), stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    while not lab.is_file():
        if replay.poll() is not None:
            sys.exit((tmp / "replay.log").read_text())
        time.sleep(0.1)
    if overrides:
        import tomllib

        import tomli_w

        from gaitsam.io.atomic import atomic_write_text

        doc = tomllib.loads(lab.read_text())
        doc["method"]["overrides"] = overrides
        atomic_write_text(lab, tomli_w.dumps(doc))
    lsl_env = {**env, "LSLAPICFG": str(lab.with_name("lab.lsl_api.cfg"))}
    recorder = subprocess.Popen(
        [sys.executable, "-c", RECORDER, str(tmp / "recorded.npz")],
        stdout=open(tmp / "recorder.log", "w"), stderr=subprocess.STDOUT, env=lsl_env,
    )  # fmt: skip
    wall0 = time.perf_counter()
    calls = ["--record-calls", str(tmp / "calls.pickle")] if record_calls else []
    live = subprocess.Popen(
        [*GAITSAM, "live", str(lab), "--no-view", "--quiet", "--duration", str(duration), *calls],
        stdout=open(tmp / "live.log", "w"), stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    code_live, cpu_live = _wait(live, duration + 600)
    wall = time.perf_counter() - wall0
    code_replay, cpu_replay = _wait(replay, 120)
    code_rec, cpu_rec = _wait(recorder, 120)
    load_after = list(os.getloadavg())
    if code_live != 0:
        sys.exit("gaitsam live failed:\n" + (tmp / "live.log").read_text()[-4000:])
    summary = json.loads((tmp / "live" / "live.json").read_text())
    replay_log = json.loads((tmp / "replay.json").read_text())
    recorded = np.load(tmp / "recorded.npz")
    live_session = Session.load(tmp / "live")
    original = Session.load(session)
    t0_live = float(live_session.metadata["lsl_t0"])
    t0_replay = float(replay_log["lsl_t0"])

    # What the recorder received: filtered estimates, capture time → received.
    stamps = recorded["gaitsam_coordinates__t"]
    received_delay_ms = 1e3 * (recorded["gaitsam_coordinates__received"] - stamps)
    live_t = stamps - t0_live
    live_q = np.array([decode_estimate(v)[0] for v in recorded["gaitsam_coordinates__values"]])
    smooth_t = recorded["gaitsam_coordinates_smoothed__t"] - t0_live
    smooth_q = np.array([decode_estimate(v)[0] for v in recorded["gaitsam_coordinates_smoothed__values"]])

    # The offline fixed-lag smoother on the recorded session (the same files, pushed in time order).
    # Through the live chain's adapter, restarted on a failure or an implausible estimate as the live loop does.
    from gaitsam.live.estimation import LiveEstimator
    from gaitsam.live.runner import plausible

    c0 = time.process_time()
    online = LiveEstimator("fixed-lag", None, overrides, live_session)
    off_t, off_q, offline_restarts = [], [], 0
    for m in live_session.measurement_stream():
        try:
            e = online.push(m)
        except RuntimeError:
            e = None
            online.restart()
            offline_restarts += 1
        if e is not None and not plausible(e.q):
            online.restart()
            offline_restarts += 1
            continue
        if e is not None and hasattr(m, "observations"):
            off_t.append(e.t)
            off_q.append(e.q)
    off_final = online.finish()
    offline_cpu = time.process_time() - c0
    off_t, off_q = np.asarray(off_t), np.asarray(off_q)

    def truth_at(t_live):
        t = np.asarray(t_live) + (t0_live - t0_replay)
        keep = (t >= original.truth.t[0] + SKIP_S) & (t <= original.truth.t[-1])
        q = np.column_stack([np.interp(t[keep], original.truth.t, col) for col in original.truth.q.T])
        return keep, q

    # Pair the live and offline filtered estimates by time (merged frames publish twice: keep the last).
    live_by_t = dict(zip(np.round(live_t, 9).tolist(), live_q, strict=True))
    off_by_t = dict(zip(np.round(off_t, 9).tolist(), off_q, strict=True))
    common = sorted(set(live_by_t) & set(off_by_t))
    a = np.array([live_by_t[t] for t in common])
    b = np.array([off_by_t[t] for t in common])
    keep_live, truth_live = truth_at(live_t)
    keep_off, truth_off = truth_at(off_t)
    keep_final, truth_final = truth_at(off_final.t)
    keep_smooth, truth_smooth = truth_at(smooth_t)
    result = {
        "session": str(session),
        "duration_s": duration,
        "method_overrides": overrides or {},
        "wall_s": wall,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "cpu_s": {
            "live_with_workers": cpu_live,
            "replay": cpu_replay,
            "recorder": cpu_rec,
            "offline_fixed_lag": offline_cpu,
        },
        "live_summary": summary,
        "latency_capture_to_publish_ms": summary["latency"]["capture_to_publish"],
        "latency_capture_to_publish_ms_per_block": summary["latency"]["per_block"],
        "latency_capture_to_recorder_ms": percentiles(received_delay_ms),
        "replay": replay_log,
        "estimates_received_by_recorder": {"filtered": int(stamps.size), "smoothed": int(smooth_t.size)},
        "live_vs_offline_fixed_lag_filtered": {"pairs": len(common), **rmsd_deg(a, b)} if common else None,
        "estimator_restarts": {"live": summary["estimator_restarts"], "offline": offline_restarts},
        "vs_truth": {
            "live_filtered": rmsd_deg(live_q[keep_live], truth_live),
            "live_smoothed": rmsd_deg(smooth_q[keep_smooth], truth_smooth) if smooth_t.size else None,
            "offline_fixed_lag_filtered": rmsd_deg(off_q[keep_off], truth_off),
            "offline_fixed_lag_final": rmsd_deg(off_final.q[keep_final], truth_final),
        },
        "exit_codes": {"live": code_live, "replay": code_replay, "recorder": code_rec},
        "work_folder": str(tmp) if keep or record_calls else None,
    }
    result["accounting"] = accounting(summary, replay_log)
    result["targets"] = targets(result)
    if record_calls:
        result["replayed_calls"] = replayed_calls(tmp / "calls.pickle")
    if not keep and not record_calls:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return result


def accounting(summary: dict, replay_log: dict) -> dict:
    """Where every published measurement went, stream by stream; ``unaccounted`` must be 0 everywhere.

    A camera frame the replay published is announced by its worker (or published after
    the live run stopped), then detected or skipped (the worker behind), received by the
    sequencer, released in time order or late (recorded, not estimated); a released frame
    with markers is pushed to the estimator or left out (decimated, dropped: counted).
    """
    streams = summary["sequencer"]["streams"]
    out: dict = {"cameras": {}, "imu": {}}
    unaccounted = 0
    for camera, worker in summary["workers"].items():
        c = streams[camera]
        entry = {
            "published_by_replay": replay_log["published"].get(camera),
            "announced": c["announced"],
            "detected": worker.get("detected"),
            "skipped_by_worker_behind": c["skipped"],
            "received": c["received"],
            "released": c["released"],
            "late_recorded_not_estimated": c["late"],
            "empty_no_marker": c["empty"],
            "unaccounted_announced": c["announced"] - c["received"] - c["skipped"],
            "unaccounted_received": c["received"] - c["released"] - c["late"],
        }
        unaccounted += abs(entry["unaccounted_announced"]) + abs(entry["unaccounted_received"])
        out["cameras"][camera] = entry
    for name, c in streams.items():
        if not name.startswith("imu_"):
            continue
        unit = name[len("imu_") :]
        entry = {
            "published_by_replay": replay_log["published"].get(unit),
            "received": c["received"],
            "released": c["released"],
            "rejected": c["rejected"],
            "late": c["late"],
            "recorded": summary["rows_written"].get(f"{name}.csv"),
            "unaccounted_received": c["received"] - c["released"] - c["rejected"] - c["late"],
        }
        unaccounted += abs(entry["unaccounted_received"])
        out["imu"][unit] = entry
    released_with_markers = sum(c["released"] - c["empty"] for n, c in streams.items() if not n.startswith("imu_"))
    pushed = summary["estimator_push"]["n"]
    left_out = summary["frames_not_estimated"]
    out["frames_released_with_markers"] = released_with_markers
    out["frames_pushed_to_the_estimator"] = pushed
    out["frames_left_out_by_reason"] = summary["frames_not_estimated_by_reason"]
    out["unaccounted_frames_released"] = released_with_markers - pushed - left_out
    out["unaccounted_total"] = unaccounted + abs(out["unaccounted_frames_released"])
    return out


def targets(result: dict) -> dict:
    """The issue's targets for the live chain, judged on one run."""
    latency = result["latency_capture_to_publish_ms"]
    agreement = result["live_vs_offline_fixed_lag_filtered"] or {}
    summary = result["live_summary"]
    pushed = result["accounting"]["frames_pushed_to_the_estimator"]
    released = result["accounting"]["frames_released_with_markers"]
    return {
        "latency_p95_ms": latency.get("p95_ms"),
        "latency_p95_le_30_ms": latency.get("p95_ms", np.inf) <= 30.0,
        "latency_p99_ms": latency.get("p99_ms"),
        "latency_p99_le_60_ms": latency.get("p99_ms", np.inf) <= 60.0,
        "frames_estimated_fraction": pushed / released if released else None,
        "catch_up_restarts": summary["estimator_catch_up_restarts"],
        "estimator_restarts": summary["estimator_restarts"],
        "kept_real_time": summary["estimator_catch_up_restarts"] == 0 and summary["frames_not_estimated"] == 0,
        "nothing_silently_dropped": result["accounting"]["unaccounted_total"] == 0,
        "live_vs_offline_mean_angle_deg": agreement.get("mean_angle_deg"),
        "live_vs_offline_le_0_2_deg": agreement.get("mean_angle_deg", np.inf) <= 0.2,
        # The looser reading: how much further from the truth the live estimate is than the offline one.
        "vs_truth_live_minus_offline_filtered_deg": result["vs_truth"]["live_filtered"]["mean_angle_deg"]
        - result["vs_truth"]["offline_fixed_lag_filtered"]["mean_angle_deg"],
        "load_average_before_after": [result["load_average_before"], result["load_average_after"]],
    }


def replayed_calls(path: Path) -> dict:
    """The live run's estimator calls made again on a fresh estimator: do its restarts reproduce?"""
    from gaitsam.live.calls import read_calls, replay_calls

    header, records, complete = read_calls(path)
    c0 = time.process_time()
    replayed = replay_calls(header, records)
    return {
        "file": str(path),
        "complete": complete,
        "records": len(records),
        "pushes": replayed.pushes,
        "skips": sum(r[0] == "skip" for r in records),
        "live_restarts": [{"record": i, "now_s": now} for i, now in replayed.live_restarts],
        "replay_implausible": [{"record": i, "t_s": t, "now_s": now} for i, t, now in replayed.implausible],
        "replay_errors": [{"record": i, "t_s": t, "now_s": now} for i, t, now in replayed.errors],
        "max_difference_live_vs_replay_rad": replayed.max_difference_rad,
        "first_difference_record": replayed.first_difference,
        "cpu_s": time.process_time() - c0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=WORK)
    parser.add_argument("--results", type=Path, default=RESULTS)
    sub = parser.add_subparsers(dest="stage", required=True)
    p = sub.add_parser("prepare", help="simulate and render the sessions")
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--duration", type=float, default=310.0)
    p = sub.add_parser("profile", help="CPU per frame of each part, alone")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument(
        "--opencv-threads",
        default="1",
        help="OpenCV threads for decoding and detection, as the live camera workers set them (1), or 'default'",
    )
    p.add_argument("--label", default=None, help="key of this profile in the JSON (default profile_seed<seed>)")
    p = sub.add_parser("run", help="replay -> live -> recorder over loopback LSL")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--duration", type=float, default=300.0)
    p.add_argument("--keep", action="store_true", help="keep the recorded live session")
    p.add_argument(
        "--record-calls",
        action="store_true",
        help="record the estimator calls of the live run and replay them offline on a fresh estimator (keeps the folder)",
    )
    p.add_argument("--label", default=None, help="key of this run in the JSON (default run_seed<seed>_<duration>s)")
    p.add_argument(
        "--merge-cameras",
        action="store_true",
        help="one smoother node for the two cameras' frames 4 ms apart (nodes.merge_tolerance_s = 0.009)",
    )
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.stage == "prepare":
        for seed in args.seeds:
            print(prepare_session(args.work, seed, args.duration))
        return
    session = find_session(args.work, args.seed)
    if args.stage == "profile":
        start_load = list(os.getloadavg())
        threads = None if args.opencv_threads == "default" else int(args.opencv_threads)
        result = {"machine": machine(), "session": str(session), **profile(session, args.frames, threads)}
        result["load_average_after"] = list(os.getloadavg())
        result["load_average_before"] = start_load
        write_result(args.results, args.label or f"profile_seed{args.seed}", result)
    else:
        overrides = {"online.filtered_std": True, "nodes.merge_tolerance_s": 0.009} if args.merge_cameras else None
        result = {
            "machine": machine(),
            **run(
                session,
                args.duration,
                args.work,
                keep=args.keep,
                overrides=overrides,
                record_calls=args.record_calls,
            ),
        }
        write_result(args.results, args.label or f"run_seed{args.seed}_{args.duration:g}s", result)
    print(
        json.dumps(
            {
                k: v
                for k, v in result.items()
                if k
                in (
                    "targets",
                    "latency_capture_to_publish_ms",
                    "cores_needed",
                    "live_vs_offline_fixed_lag_filtered",
                    "estimator_restarts",
                    "replayed_calls",
                )
            },
            indent=1,
        )[:3000]
    )


if __name__ == "__main__":
    main()
