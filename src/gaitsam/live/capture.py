"""Cameras: frames from OpenCV ``VideoCapture`` stamped on the LSL clock, detected in a worker per camera.

Each camera has a worker (a process by default: the corner refinement of
:mod:`gaitsam.vision.detect` is numpy code that holds the GIL, and would otherwise
compete with the estimator for one core).  A worker reads its frames, announces each
capture to the live loop at once, detects the bracelets' markers, turns them into
marker pose rows in R0 (:class:`gaitsam.vision.fusion.MarkerStreamFusion`) and sends
them back.  Where a frame's time comes from depends on the source:

- **a frame-trigger stream** (``frame_stream`` in the lab config: camera-sync software,
  or ``gaitsam replay``): each trigger names a frame of the video and carries its
  capture time; the worker decodes that frame when the trigger arrives;
- **a video file** without triggers: played at its own timestamps (its sidecar
  ``<video>.timestamps.csv``, else its frame rate) from the moment it opens, each frame
  stamped with the time it is due;
- **a USB camera or a stream URL**: each frame stamped when ``read`` returns it, minus
  the camera's ``latency_s`` (exposure to delivery).

A worker that falls behind (a frame already ``max_frame_age_s`` old when decoded)
skips its detection and says so; the live loop counts it.

Messages on the queue (tuples, first item the kind)::

    ("ready", camera, {"source": ..., "fps": ..., "image_size": ...})
    ("captured", camera, index, t)            # t: session time of the capture
    ("frame", camera, index, t, observations, timing)
    ("skipped", camera, index, t)
    ("error", camera, message)
    ("end", camera, stats)
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaitsam.live.config import CameraConfig, DetectionConfig

TRIGGER_SILENCE_S = 1.0
"""A frame-trigger stream silent this long (s) is checked for its outlet; gone, the source has ended."""


@dataclass
class CameraWorkerSpec:
    """Everything a camera worker needs (picklable, for a spawned process).

    Attributes
    ----------
    config : CameraConfig
    camera : gaitsam.vision.camera.Camera
        Intrinsics and pose in R0, named as in the lab config.
    bracelets : gaitsam.vision.detect.BraceletMap
    detection : DetectionConfig
    lsl_t0 : float
        The session's origin on the LSL clock.
    max_frame_age_s : float
    resolve_timeout_s : float
    clock_sync : bool
    opencv_threads : int or None
        OpenCV's threads in the worker process (``cv2.setNumThreads``); None leaves OpenCV's
        default (worker threads, ``detection.processes = false``, share the live process's).
    """

    config: CameraConfig
    camera: object
    bracelets: object
    detection: DetectionConfig
    lsl_t0: float
    max_frame_age_s: float = 0.5
    resolve_timeout_s: float = 30.0
    clock_sync: bool = True
    opencv_threads: int | None = 1


@dataclass
class CapturedFrame:
    """One decoded frame: index in its source, capture time and arrival time (LSL clock), image."""

    index: int
    t_capture: float
    t_arrival: float
    image: np.ndarray


class _VideoFile:
    """A video file read frame by frame: decoded (gray) or passed over without decoding.

    Asking FFmpeg not to convert to BGR hands over the luma plane of MJPG and MPEG-4
    frames, which is what detection needs and cheaper than decoding to BGR; a codec
    whose raw frames are not a luma plane is reopened with the conversion.
    """

    def __init__(self, path) -> None:
        import cv2

        from gaitsam.vision.video import quiet_opencv, sidecar_path

        self.path = Path(path)
        self.sidecar = sidecar_path(self.path)
        self.capture = cv2.VideoCapture(str(self.path))
        if not self.capture.isOpened():
            raise OSError(f"{self.path}: cannot be opened as a video")
        self.fps = float(self.capture.get(cv2.CAP_PROP_FPS)) or None
        self.frame_count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT))
        width = int(self.capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(self.capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.image_size = (width, height)
        self._pending = None  # the first frame, decoded to find out whether luma works
        if self.capture.set(cv2.CAP_PROP_CONVERT_RGB, 0):
            with quiet_opencv():
                ok, probe = self.capture.read()
            if ok and probe is not None and probe.shape == (height, width):
                self._pending = probe
            else:
                self.capture.release()
                self.capture = cv2.VideoCapture(str(self.path))
        self.frames_read = 0

    def times(self) -> np.ndarray:
        """Frame times (s): the sidecar's, else the frame rate's."""
        from gaitsam.vision.video import read_timestamps_csv

        if self.sidecar.is_file():
            return read_timestamps_csv(self.sidecar)
        return np.arange(self.frame_count) / (self.fps or 30.0)

    def skip(self) -> bool:
        """Pass over the next frame without decoding it; False at the end of the file."""
        if self._pending is not None:
            self._pending = None
            ok = True
        else:
            ok = self.capture.grab()
        self.frames_read += int(ok)
        return bool(ok)

    def read(self) -> np.ndarray | None:
        """The next frame, gray; None at the end of the file."""
        from gaitsam.vision.camera import to_gray
        from gaitsam.vision.video import quiet_opencv

        if self._pending is not None:
            image, self._pending = self._pending, None
        else:
            with quiet_opencv():
                ok, image = self.capture.read()
            if not ok or image is None:
                return None
        self.frames_read += 1
        return to_gray(image)

    def close(self) -> None:
        self.capture.release()


class FrameSource:
    """Frames of one camera with their capture times on the LSL clock (module docstring)."""

    def __init__(self, config: CameraConfig, *, resolve_timeout_s: float = 30.0, clock_sync: bool = True) -> None:
        self.config = config
        self.resolve_timeout_s = resolve_timeout_s
        self.clock_sync = clock_sync
        self.fps: float | None = None
        self.image_size: tuple[int, int] | None = None

    def frames(self, stop, announce, skipped) -> Iterator[CapturedFrame]:
        """Decoded frames until ``stop`` is set or the source ends.

        ``announce(number, t_capture)`` is called for every frame as soon as it is
        captured (before decoding), ``skipped(number, t_capture)`` for those passed over.
        """
        self.announce, self.skipped = announce, skipped
        c = self.config
        if c.frame_stream:
            if not c.is_file:
                raise ValueError(
                    f"[cameras.{c.name}] frame_stream is for video files; a live camera stamps its frames on arrival"
                )
            yield from self._triggered(stop)
        elif c.is_file:
            yield from self._paced(stop)
        else:
            yield from self._capture(stop)

    def _open_video(self) -> _VideoFile:
        video = _VideoFile(self.config.source)
        self.fps, self.image_size = video.fps, video.image_size
        return video

    def _triggered(self, stop) -> Iterator[CapturedFrame]:
        """One frame per trigger; when triggers queue up (the worker is behind), only the newest is decoded."""
        from gaitsam.live.lsl import FrameTriggerInlet, local_clock

        video = self._open_video()
        triggers = FrameTriggerInlet(
            self.config.frame_stream, timeout=self.resolve_timeout_s, clock_sync=self.clock_sync
        )
        silent_since = local_clock()
        try:
            while not stop.is_set():
                trigger = triggers.pull(timeout=0.2)
                if trigger is None:
                    # A replay stopped early (--duration) leaves the video unfinished: the source
                    # has ended when its trigger stream is gone, not when the video is.
                    if local_clock() - silent_since > TRIGGER_SILENCE_S and triggers.gone():
                        return
                    continue
                silent_since = local_clock()
                queued = [trigger]
                while (more := triggers.pull(timeout=0.0)) is not None:
                    queued.append(more)
                arrival = local_clock()
                for number, t_capture in queued:
                    self.announce(number, t_capture)
                for number, t_capture in queued[:-1]:
                    if not video.skip():
                        return
                    self.skipped(number, t_capture)
                number, t_capture = queued[-1]
                image = video.read()
                if image is None:
                    return  # the video ended
                yield CapturedFrame(number, t_capture, arrival, image)
                if video.frames_read >= video.frame_count > 0:
                    return
        finally:
            triggers.close()
            video.close()

    def _paced(self, stop) -> Iterator[CapturedFrame]:
        """The video at its own timestamps; frames whose time has passed when due are skipped."""
        from gaitsam.live.lsl import local_clock

        video = self._open_video()
        times = video.times()
        start = local_clock() - times[0] if times.size else 0.0
        try:
            for k, t in enumerate(times.tolist()):
                if stop.is_set():
                    return
                due = start + t
                next_due = start + times[k + 1] if k + 1 < times.size else np.inf
                wait = due - local_clock()
                if wait > 0:
                    time.sleep(wait)
                self.announce(k, due)
                if local_clock() >= next_due:  # behind by a whole frame: skip this one
                    if not video.skip():
                        return
                    self.skipped(k, due)
                    continue
                image = video.read()
                if image is None:
                    return
                yield CapturedFrame(k, due, local_clock(), image)
        finally:
            video.close()

    def _capture(self, stop) -> Iterator[CapturedFrame]:
        import cv2

        from gaitsam.live.lsl import local_clock

        capture = cv2.VideoCapture(self.config.source)
        if not capture.isOpened():
            raise OSError(
                f"camera {self.config.name}: cannot open source {self.config.source!r} (USB index or URL); check the "
                "cable and that no other program holds the camera"
            )
        self.fps = float(capture.get(cv2.CAP_PROP_FPS)) or None
        self.image_size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        index = 0
        try:
            while not stop.is_set():
                ok, image = capture.read()
                arrival = local_clock()
                if not ok:
                    return
                self.announce(index, arrival - self.config.latency_s)
                yield CapturedFrame(index, arrival - self.config.latency_s, arrival, image)
                index += 1
        finally:
            capture.release()


def camera_worker(spec: CameraWorkerSpec, queue, stop, *, nice: int = 0) -> None:
    """Read, stamp and detect one camera's frames until ``stop`` is set or the source ends.

    ``nice`` is added to the niceness of the calling process (give it in a worker process only).
    """
    name = spec.config.name
    try:
        if nice:
            os.nice(nice)
        _run_worker(spec, queue, stop)
    except BaseException as e:  # the live loop must hear of it, whatever it was
        queue.put(("error", name, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}"))


def _run_worker(spec: CameraWorkerSpec, queue, stop) -> None:
    from threadpoolctl import threadpool_limits

    from gaitsam.live.lsl import local_clock
    from gaitsam.vision.fusion import MarkerStreamFusion

    name = spec.config.name
    d = spec.detection
    source = FrameSource(spec.config, resolve_timeout_s=spec.resolve_timeout_s, clock_sync=spec.clock_sync)
    detector = spec.bracelets.detector(
        spec.camera, downscale=d.downscale, roi_tracking=d.roi_tracking, corner_refinement=d.corner_refinement
    )
    stats = {"frames": 0, "detected": 0, "skipped": 0, "cpu_s": 0.0}
    cpu0 = time.process_time()
    ready = False

    def say_ready() -> None:
        nonlocal ready
        if not ready:
            queue.put(("ready", name, {"source": str(spec.config.source), "fps": source.fps}))
            ready = True

    def announce(number: int, t_capture: float) -> None:
        say_ready()
        stats["frames"] += 1
        queue.put(("captured", name, number, t_capture - spec.lsl_t0))

    def skipped(number: int, t_capture: float) -> None:
        stats["skipped"] += 1
        queue.put(("skipped", name, number, t_capture - spec.lsl_t0))

    # One BLAS thread: the marker arrays are small, and the estimator needs the other core.
    # One OpenCV thread too: a worker decodes and detects one camera, and OpenCV's pool
    # spreading each frame over the cores cost ~5 % more CPU than one thread
    # (``scripts/bench_live.py profile``), taken from the estimator's core.
    if spec.opencv_threads is not None:
        import cv2

        cv2.setNumThreads(spec.opencv_threads)
    with threadpool_limits(limits=1):
        for frame in source.frames(_ParentWatch(stop), announce, skipped):
            if tuple(source.image_size) != tuple(spec.camera.image_size):
                raise ValueError(
                    f"camera {name}: frames are {source.image_size[0]}×{source.image_size[1]} but its calibration "
                    f"is {spec.camera.image_size[0]}×{spec.camera.image_size[1]}; use the calibration made at this "
                    "resolution"
                )
            t = frame.t_capture - spec.lsl_t0
            decoded = local_clock()
            if decoded - frame.t_capture > spec.max_frame_age_s:
                skipped(frame.index, frame.t_capture)
                detector.reset()  # the tracked boxes are stale after a gap
                continue
            detector.detect(frame.image)
            fusion = MarkerStreamFusion(spec.bracelets)
            fusion.add(spec.camera, frame.index, t, detector.detections_)
            detected = local_clock()
            stats["detected"] += 1
            timing = {
                "arrival": frame.t_arrival - frame.t_capture,
                "decoded": decoded - frame.t_capture,
                "detected": detected - frame.t_capture,
            }
            queue.put(("frame", name, frame.index, t, fusion.to_observations(), timing))
    say_ready()
    stats["cpu_s"] = time.process_time() - cpu0
    queue.put(("end", name, stats))


class _ParentWatch:
    """A stop event that is also set when the live loop's process is gone (killed).

    A worker process outlives a parent killed with SIGKILL; it notices that it was
    re-parented and stops, rather than reading a camera for nobody.
    """

    def __init__(self, stop) -> None:
        self.stop = stop
        self.parent = os.getppid()

    def is_set(self) -> bool:
        return self.stop.is_set() or os.getppid() != self.parent


def describe_source(config: CameraConfig) -> str:
    if config.frame_stream:
        return f"{Path(str(config.source)).name} on the triggers of {config.frame_stream}"
    if config.is_file:
        return f"{Path(str(config.source)).name} at its frame rate"
    return f"camera {config.source!r}"
