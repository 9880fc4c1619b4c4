"""All cameras' marker detections as one marker stream in R0.

One row per (camera, marker, frame): the marker pose in R0,
``w_T_marker = w_T_camera · c_T_marker``, for both IPPE solutions, with the
reprojection errors and the four pixel corners.  Cameras are **not** averaged:
each observation becomes its own factor in the estimators (docs/architecture.md, marker
factor), which weighs it by its own quality and resolves its flip against the
prediction.  A marker not detected in a frame has no row; ids that belong to no
bracelet are counted in :attr:`MarkerStreamFusion.unknown_ids_` and dropped.

The CSV layout (the session's marker stream, see :data:`MARKER_STREAM_COLUMNS`)::

    t,frame,camera,unit,role,marker_id,px,py,pz,qw,qx,qy,qz,reproj_error,
    alt_px,alt_py,alt_pz,alt_qw,alt_qx,alt_qy,alt_qz,alt_reproj_error,c0x,c0y,...,c3y

positions in metres in R0, quaternions (w, x, y, z) of the marker frame in R0,
errors and corners in pixels.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaitsam.conventions import matrix_to_quat
from gaitsam.io.atomic import atomic_write_text
from gaitsam.session import MARKER_COLUMNS
from gaitsam.vision.camera import Camera
from gaitsam.vision.detect import BraceletMap, MarkerDetection
from gaitsam.vision.dictionary import VisionError

# One source of truth for the marker stream layout: the session module.
MARKER_STREAM_COLUMNS: tuple[str, ...] = MARKER_COLUMNS
TEXT_COLUMNS = ("camera", "unit", "role")
INTEGER_COLUMNS = ("frame", "marker_id")


class MarkerStreamFusion:
    """Collect per-camera detections into the session's marker stream.

    Parameters
    ----------
    bracelets : BraceletMap
        Maps ids to (unit, role).

    Attributes
    ----------
    rows_ : list[dict]
        One dict per observation, keys :data:`MARKER_STREAM_COLUMNS`.
    unknown_ids_ : Counter
        Detected ids that belong to no bracelet, with their counts.
    """

    def __init__(self, bracelets: BraceletMap) -> None:
        self.bracelets = bracelets
        self.rows_: list[dict] = []
        self.unknown_ids_: Counter = Counter()

    def add(
        self, camera: Camera, frame: int, t: float, detections: list[MarkerDetection], *, time_offset: float = 0.0
    ) -> MarkerStreamFusion:
        """Add one frame of one camera; ``time_offset`` (s) is added to ``t`` (camera synchronisation)."""
        w_T_camera = camera.require_extrinsics()
        known = []
        for d in detections:
            if d.marker_id in self.bracelets.markers:
                known.append(d)
            else:
                self.unknown_ids_[d.marker_id] += 1
        if not known:
            return self
        # Both IPPE poses of every marker in R0, their quaternions in one call: per marker,
        # a conversion costs as much as the whole frame's batch (the live camera workers).
        c_T = np.stack([pose for d in known for pose in (d.c_T_marker, d.c_T_marker_alt)])
        w_T = w_T_camera @ c_T
        quats = matrix_to_quat(w_T[:, :3, :3])
        for i, d in enumerate(known):
            unit, role = self.bracelets.markers[d.marker_id]
            w_T_marker, w_T_alt = w_T[2 * i], w_T[2 * i + 1]
            q, q_alt = quats[2 * i], quats[2 * i + 1]
            row = {
                "t": float(t) + time_offset,
                "frame": int(frame),
                "camera": camera.name,
                "unit": unit,
                "role": role,
                "marker_id": int(d.marker_id),
                "px": w_T_marker[0, 3],
                "py": w_T_marker[1, 3],
                "pz": w_T_marker[2, 3],
                "qw": q[0],
                "qx": q[1],
                "qy": q[2],
                "qz": q[3],
                "reproj_error": d.reproj_error,
                "alt_px": w_T_alt[0, 3],
                "alt_py": w_T_alt[1, 3],
                "alt_pz": w_T_alt[2, 3],
                "alt_qw": q_alt[0],
                "alt_qx": q_alt[1],
                "alt_qy": q_alt[2],
                "alt_qz": q_alt[3],
                "alt_reproj_error": d.alt_reproj_error,
            }
            for k in range(4):
                row[f"c{k}x"] = float(d.corners[k, 0])
                row[f"c{k}y"] = float(d.corners[k, 1])
            self.rows_.append(row)
        return self

    def sorted_rows(self) -> list[dict]:
        """Rows in time order, then camera, then marker id."""
        return sorted(self.rows_, key=lambda r: (r["t"], r["camera"], r["marker_id"]))

    def to_csv(self) -> str:
        return marker_rows_to_csv(self.sorted_rows())

    def save(self, path: str | Path) -> Path:
        """Write the marker stream CSV atomically."""
        return atomic_write_text(path, self.to_csv())

    def to_observations(self):
        """The stream as a :class:`gaitsam.session.MarkerObservations`."""
        from gaitsam.session import MarkerObservations

        rows = self.sorted_rows()
        if not rows:
            return MarkerObservations.empty()

        def col(name: str) -> list:
            return [r[name] for r in rows]

        def cols(*names: str) -> np.ndarray:
            return np.column_stack([col(n) for n in names])

        return MarkerObservations(
            t=col("t"),
            frame=col("frame"),
            camera=col("camera"),
            unit=col("unit"),
            role=col("role"),
            marker_id=col("marker_id"),
            position=cols("px", "py", "pz"),
            quaternion=cols("qw", "qx", "qy", "qz"),
            reproj_error=col("reproj_error"),
            alt_position=cols("alt_px", "alt_py", "alt_pz"),
            alt_quaternion=cols("alt_qw", "alt_qx", "alt_qy", "alt_qz"),
            alt_reproj_error=col("alt_reproj_error"),
            corners=cols(*(f"c{k}{a}" for k in range(4) for a in "xy")).reshape(-1, 4, 2),
        )


@dataclass
class VideoReport:
    """What happened while reading one camera's video."""

    camera: str
    video: Path
    frames_read: int
    observations: int
    truncated: bool
    dropped_frames: list[tuple[int, int]]
    timestamp_source: str
    messages: list[str]
    seconds: float


def detect_video(
    video: str | Path,
    camera: Camera,
    bracelets: BraceletMap,
    *,
    timestamps: str | Path | None = None,
    progress: bool | None = None,
    downscale: float = 1.0,
    roi_tracking: bool = True,
    position: int = 0,
) -> tuple[list[tuple[int, float, list[MarkerDetection]]], VideoReport]:
    """Detect the bracelets' markers in every frame of one camera's video.

    Returns the per-frame detections ``(frame index, t, detections)`` and a
    :class:`VideoReport`.  Runs in a worker thread in :func:`detect_videos`: OpenCV
    releases the GIL while it decodes and detects.
    """
    from gaitsam.vision.video import VideoReader

    sidecar = "auto" if timestamps is None else timestamps
    reader = VideoReader(video, timestamps=sidecar, progress=progress, gray=True, warn=False, position=position)
    if reader.image_size != camera.image_size:
        raise VisionError(
            f"{video}: frames are {reader.image_size[0]}×{reader.image_size[1]} but camera {camera.name!r} "
            f"was calibrated at {camera.image_size[0]}×{camera.image_size[1]}; use that camera's calibration"
        )
    detector = bracelets.detector(camera, downscale=downscale, roi_tracking=roi_tracking)
    frames = []
    start = time.perf_counter()
    for frame in reader:
        detector.detect(frame.image)
        frames.append((frame.index, frame.t, detector.detections_))
    report = VideoReport(
        camera=camera.name,
        video=Path(video),
        frames_read=reader.frames_read_,
        observations=sum(len(d) for _, _, d in frames),
        truncated=reader.truncated_,
        dropped_frames=reader.dropped_frames_,
        timestamp_source=reader.timestamp_source_,
        messages=list(reader.messages_),
        seconds=time.perf_counter() - start,
    )
    return frames, report


def detect_videos(
    videos: list[str | Path],
    cameras: list[Camera],
    bracelets: BraceletMap,
    *,
    timestamps: list[str | Path | None] | None = None,
    time_offsets: list[float] | None = None,
    progress: bool | None = None,
    downscale: float = 1.0,
    roi_tracking: bool = True,
    workers: int = 2,
    processes: bool = False,
) -> tuple[MarkerStreamFusion, list[VideoReport]]:
    """Detect the bracelets' markers in one video per camera and fuse them into one stream.

    Parameters
    ----------
    videos, cameras : lists of equal length
        ``videos[k]`` was recorded by ``cameras[k]`` (with ``w_T_camera``).
    bracelets : BraceletMap
    timestamps : list of sidecar CSV paths (or None for automatic), optional
    time_offsets : list of float, optional
        Added to each camera's times (s) to put all cameras on one clock.
    progress : bool or None
        progress per video (None: automatic on long videos).
    downscale : float
        Detection downscale factor (see :class:`~gaitsam.vision.detect.MarkerDetector`).
    roi_tracking : bool
        Search around the previous frame's markers (see :class:`~gaitsam.vision.detect.MarkerDetector`).
    workers : int
        Videos decoded and searched at the same time.
    processes : bool
        One process per video instead of one thread: the corner refinement is numpy code
        that holds the GIL, so threads share one core for it; processes cost ~1 s to start.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

    if len(videos) != len(cameras):
        raise VisionError(f"{len(videos)} video(s) but {len(cameras)} camera file(s); give one camera per video")
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise VisionError(f"camera names must differ, got {names}; set camera_name in the camera YAML files")
    for camera in cameras:
        camera.require_extrinsics()
    timestamps = timestamps or [None] * len(videos)
    time_offsets = time_offsets or [0.0] * len(videos)
    kwargs = {"progress": progress, "downscale": downscale, "roi_tracking": roi_tracking}
    n_workers = max(1, min(workers, len(videos)))
    if processes:
        pool = ProcessPoolExecutor(n_workers, mp_context=multiprocessing.get_context("spawn"))
    else:
        pool = ThreadPoolExecutor(n_workers)
    with pool:
        futures = [
            pool.submit(detect_video, video, camera, bracelets, timestamps=sidecar, position=k, **kwargs)
            for k, (video, camera, sidecar) in enumerate(zip(videos, cameras, timestamps, strict=True))
        ]
        results = [f.result() for f in futures]
    fusion = MarkerStreamFusion(bracelets)
    reports = []
    for camera, offset, (frames, report) in zip(cameras, time_offsets, results, strict=True):
        for index, t, detections in frames:
            fusion.add(camera, index, t, detections, time_offset=offset)
        reports.append(report)
    return fusion, reports


def _format(value) -> str:
    if isinstance(value, str):
        if "," in value or "\n" in value:
            raise VisionError(f"marker stream text field {value!r} may not contain commas or newlines")
        return value
    if isinstance(value, int | np.integer):
        return str(int(value))
    return repr(float(value))


def marker_rows_to_csv(rows: list[dict]) -> str:
    lines = [",".join(MARKER_STREAM_COLUMNS)]
    for row in rows:
        lines.append(",".join(_format(row[c]) for c in MARKER_STREAM_COLUMNS))
    return "\n".join(lines) + "\n"


def read_marker_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a marker stream CSV into columns (text columns as object arrays); errors name the line."""
    path = Path(path)
    if not path.is_file():
        raise VisionError(f"marker stream {path} not found")
    lines = path.read_text(encoding="utf-8").splitlines()
    if not lines:
        raise VisionError(f"{path}: empty; expected a header line {','.join(MARKER_STREAM_COLUMNS)}")
    header = lines[0].split(",")
    missing = [c for c in MARKER_STREAM_COLUMNS if c not in header]
    if missing:
        raise VisionError(f"{path}: missing columns {missing}")
    index = {c: header.index(c) for c in MARKER_STREAM_COLUMNS}
    columns: dict[str, list] = {c: [] for c in MARKER_STREAM_COLUMNS}
    for number, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        if len(fields) != len(header):
            raise VisionError(f"{path}, line {number}: {len(fields)} fields, header has {len(header)}")
        try:
            for c in MARKER_STREAM_COLUMNS:
                value = fields[index[c]]
                if c in TEXT_COLUMNS:
                    columns[c].append(value)
                elif c in INTEGER_COLUMNS:
                    columns[c].append(int(value))
                else:
                    columns[c].append(float(value))
        except ValueError:
            raise VisionError(f"{path}, line {number}: column {c!r} = {fields[index[c]]!r} is not a number") from None
    out = {}
    for c, values in columns.items():
        if c in TEXT_COLUMNS:
            out[c] = np.array(values, dtype=object)
        elif c in INTEGER_COLUMNS:
            out[c] = np.array(values, dtype=int)
        else:
            out[c] = np.array(values, dtype=float)
    return out
