"""Throughput of video decoding + ArUco detection for two 1080p 60 Hz camera streams.

Renders (once, cached) a synthetic two-camera recording of three bracelets (9 markers
of 3.6 cm, ~2 m away, moving like heels and sacrum) with :mod:`gaitsam.vision.render`,
then times, per configuration:

- decoding only (``VideoReader``, gray frames);
- decoding + full-image detection with gaitsam's sub-pixel edge refinement;
- decoding + ROI tracking (search around the previous frame's markers, full search
  every 10 frames);
- the same, with the two videos processed at once in two threads (``detect_videos``),
  which is what ``gaitsam detect`` does.

Real time for the pair is 2 × 60 = 120 frames/s; the issue's target is ≥ 2× real time.

Usage::

    python scripts/bench_vision.py [--seconds 2] [--codec MJPG] [--out scripts/results/bench_vision.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.conventions import MARKER_SIZE_M, pose_matrix
from gaitsam.io.atomic import atomic_write_text
from gaitsam.subject import Subject, default_bracelet
from gaitsam.vision import BraceletMap, Camera, VideoReader, VideoWriter, render_markers
from gaitsam.vision.fusion import detect_video, detect_videos
from gaitsam.vision.render import look_at

FPS = 60.0
SIZE = (1920, 1080)
DICT = "DICT_4X4_50"
FACING_BACKWARDS = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def unit_poses(t: float) -> dict[str, np.ndarray]:
    """Sacrum and heels walking on a treadmill (1 Hz strides), all facing the cameras."""
    phase = 2 * np.pi * 1.0 * t
    out = {"sacrum": pose_matrix(FACING_BACKWARDS, [0.0, 0.95 + 0.02 * np.sin(2 * phase), 0.0])}
    for side, sign, shift in (("heel_r", 1.0, 0.0), ("heel_l", -1.0, np.pi)):
        swing = np.sin(phase + shift)
        R = Rotation.from_euler("z", 20.0 * swing, degrees=True).as_matrix() @ FACING_BACKWARDS
        out[side] = pose_matrix(R, [0.3 * swing, 0.08 + 0.05 * max(swing, 0.0), 0.1 * sign])
    return out


def make_recording(folder: Path, seconds: float, codec: str) -> tuple[list[Path], list[Camera], BraceletMap]:
    subject = Subject()
    for unit in subject.units.values():
        unit.unit_T_left, unit.unit_T_right = default_bracelet(side_offset=0.05)
    bracelets = BraceletMap.from_subject(subject, DICT)
    cameras = [
        Camera.from_fov(SIZE, 70.0, name=name, w_T_camera=look_at([-2.2, 0.9, z], [0.0, 0.5, 0.0]))
        for name, z in (("cam1", -0.4), ("cam2", 0.4))
    ]
    suffix = ".avi" if codec in ("MJPG", "FFV1", "XVID") else ".mp4"
    videos = [folder / f"{c.name}_{codec}{suffix}" for c in cameras]
    if all(v.is_file() for v in videos):
        return videos, cameras, bracelets
    rng = np.random.default_rng(0)
    n = round(seconds * FPS)
    for camera, path in zip(cameras, videos, strict=True):
        with VideoWriter(path, FPS, SIZE, fourcc=codec) as video:
            for k in range(n):
                t = k / FPS
                poses = {}
                for unit_name, w_T_unit in unit_poses(t).items():
                    unit = subject.units[unit_name]
                    for role, marker_id in unit.marker_ids.items():
                        poses[marker_id] = w_T_unit @ unit.unit_T_marker(role)
                video.write(render_markers(camera, poses, MARKER_SIZE_M, DICT, noise_std=2.0, rng=rng), t=t)
    return videos, cameras, bracelets


def rates(frames: int, wall: float, cpu: float) -> dict:
    """Wall-clock and CPU-time rates.  On a shared machine the wall clock includes other
    processes' load; CPU seconds are what this work itself costs."""
    return {
        "frames": frames,
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "frames_per_wall_s": frames / wall,
        "frames_per_cpu_s": frames / cpu,
        "cpu_ms_per_frame": 1e3 * cpu / frames,
    }


def time_decode(video: Path) -> dict:
    wall, cpu = time.perf_counter(), time.process_time()
    n = sum(1 for _ in VideoReader(video, gray=True, warn=False))
    return rates(n, time.perf_counter() - wall, time.process_time() - cpu)


def time_detect(video: Path, camera: Camera, bracelets: BraceletMap, **kwargs) -> dict:
    wall, cpu = time.perf_counter(), time.process_time()
    _, report = detect_video(video, camera, bracelets, progress=False, **kwargs)
    out = rates(report.frames_read, time.perf_counter() - wall, time.process_time() - cpu)
    out["observations_per_frame"] = report.observations / max(report.frames_read, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="length of the synthetic recording")
    parser.add_argument("--codec", default="MJPG", help="MJPG (default), mp4v, XVID or FFV1")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "gaitsam_bench_vision")
    parser.add_argument("--out", type=Path, default=Path("scripts/results/bench_vision.json"))
    args = parser.parse_args()

    args.cache.mkdir(parents=True, exist_ok=True)
    cv2.setNumThreads(1)  # one core per stream: the two streams run in two threads
    videos, cameras, bracelets = make_recording(args.cache, args.seconds, args.codec)
    load_before = os.getloadavg()
    results: dict = {}
    results["decode_only"] = time_decode(videos[0])
    results["full_search"] = time_detect(videos[0], cameras[0], bracelets, roi_tracking=False)
    results["roi_tracking"] = time_detect(videos[0], cameras[0], bracelets, roi_tracking=True)
    wall, cpu = time.perf_counter(), time.process_time()
    fusion, reports = detect_videos(videos, cameras, bracelets, progress=False, roi_tracking=True, workers=2)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    frames = sum(r.frames_read for r in reports)
    pair = rates(frames, wall, cpu)
    pair["observations"] = len(fusion.rows_)
    pair["times_real_time_wall"] = frames / wall / (2 * FPS)
    results["two_streams_two_threads"] = pair
    wall, cpu = time.perf_counter(), time.process_time()
    fusion, reports = detect_videos(
        videos, cameras, bracelets, progress=False, roi_tracking=True, workers=2, processes=True
    )
    wall = time.perf_counter() - wall
    frames = sum(r.frames_read for r in reports)
    # Worker CPU is not in this process's process_time: take the workers' own busy time.
    worker_seconds = sum(r.seconds for r in reports)
    pair = rates(frames, wall, worker_seconds)
    pair["observations"] = len(fusion.rows_)
    pair["times_real_time_wall"] = frames / wall / (2 * FPS)
    pair["note"] = "cpu_seconds here are the two workers' wall-clock busy time (an upper bound on their CPU)"
    results["two_streams_two_processes"] = pair
    cores = os.cpu_count() or 1
    for value in results.values():
        # If this machine's cores were ours alone: CPU-bound work spread over all cores.
        value["times_real_time_for_two_streams_if_cores_idle"] = cores * value["frames_per_cpu_s"] / (2 * FPS)
    decode_ms = results["decode_only"]["cpu_ms_per_frame"]
    results["cpu_ms_per_frame"] = {
        "decode": decode_ms,
        "detect_full_search": results["full_search"]["cpu_ms_per_frame"] - decode_ms,
        "detect_roi_tracking": results["roi_tracking"]["cpu_ms_per_frame"] - decode_ms,
    }
    record = {
        "benchmark": "vision decode + detect, two 1080p 60 Hz streams",
        "codec": args.codec,
        "video_bytes_per_frame": videos[0].stat().st_size / results["decode_only"]["frames"],
        "markers_per_frame_rendered": 9,
        "target_times_real_time": 2.0,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "opencv": cv2.__version__,
            "load_average_before": load_before,
            "load_average_after": os.getloadavg(),
        },
        "results": results,
    }
    atomic_write_text(args.out, json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
