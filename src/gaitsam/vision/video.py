"""Video decoding with per-frame timestamps, dropped-frame and truncation checks.

Timestamps come from a sidecar CSV when the recording software wrote one (columns
``frame,t``, ``t`` in seconds, one row per frame in the video's order; the default
name is ``<video stem>.timestamps.csv`` beside the video), otherwise from the
container (``CAP_PROP_POS_MSEC``).  A camera that drops frames leaves a gap in the
sidecar timestamps (the container of a constant-rate file cannot show it): gaps
longer than 1.5 nominal periods are reported as dropped frames.

A file that cannot be opened is an error; a file that ends before the frame count
its container declares (a recording cut short, a partial copy) keeps the frames
read so far and says so in :attr:`VideoReader.messages_` and with a warning.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gaitsam.vision.dictionary import VisionError

_QUIET_LOCK = threading.Lock()
_QUIET_STATE = {"depth": 0, "level": None}


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's log below errors while reading luma planes.

    FFmpeg's wrapper warns on every new capture that it hands over the raw Y plane
    ("unsupported picture format ... treated as 8UC1"), which is exactly what is asked
    for.  Reference-counted, so concurrent readers in threads restore the level once.
    """
    with _QUIET_LOCK:
        if _QUIET_STATE["depth"] == 0:
            _QUIET_STATE["level"] = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        _QUIET_STATE["depth"] += 1
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _QUIET_STATE["depth"] -= 1
            if _QUIET_STATE["depth"] == 0:
                cv2.utils.logging.setLogLevel(_QUIET_STATE["level"])


class VideoWarning(UserWarning):
    """Something about a video the user should know (truncated, dropped frames)."""


@dataclass
class Frame:
    """One decoded frame: its index in the file, capture time (s) and image (BGR)."""

    index: int
    t: float
    image: np.ndarray


def sidecar_path(video: str | Path) -> Path:
    """Default sidecar timestamp CSV of ``video``: ``<stem>.timestamps.csv`` beside it."""
    video = Path(video)
    return video.with_name(video.stem + ".timestamps.csv")


def read_timestamps_csv(path: str | Path) -> np.ndarray:
    """Frame times (s) from a sidecar CSV with columns ``frame,t``; errors name the row."""
    path = Path(path)
    if not path.is_file():
        raise VisionError(f"timestamp file {path} not found")
    lines = path.read_text(encoding="utf-8").splitlines()
    if not lines:
        raise VisionError(f"{path}: empty timestamp file; expected a header 'frame,t' and one row per frame")
    header = [h.strip() for h in lines[0].split(",")]
    if "t" not in header:
        raise VisionError(f"{path}: no 't' column in header {header}; expected 'frame,t' (t in seconds)")
    col = header.index("t")
    times = []
    for row, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            times.append(float(line.split(",")[col]))
        except (ValueError, IndexError):
            raise VisionError(f"{path}, line {row}: cannot read a time from {line!r}") from None
    t = np.asarray(times)
    if t.size and not np.all(np.isfinite(t)):
        raise VisionError(f"{path}: non-finite timestamps")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise VisionError(
            f"{path}, line {bad[0] + 3}: timestamps must increase strictly "
            f"({t[bad[0]]} then {t[bad[0] + 1]}); is the t column in seconds and the file in frame order?"
        )
    return t


def dropped_frames(t: np.ndarray, fps: float | None = None) -> list[tuple[int, int]]:
    """``(frame index after the gap, number of frames missing)`` for each gap in ``t``.

    The nominal period is ``1 / fps`` if given, else the median interval.
    """
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return []
    dt = np.diff(t)
    period = 1.0 / fps if fps else float(np.median(dt))
    out = []
    for i in np.flatnonzero(dt > 1.5 * period):
        out.append((int(i + 1), round(dt[i] / period) - 1))
    return out


class VideoReader:
    """Iterate over the frames of a video with their timestamps.

    Parameters
    ----------
    path : path
    timestamps : path, "auto" or None
        Sidecar CSV; ``"auto"`` (default) uses :func:`sidecar_path` when it exists; ``None``
        always uses the container's timestamps.
    progress : bool or None
        Show progress (:mod:`gaitsam.progress`); ``None`` shows it for videos longer than 600 frames
        (redrawn on a terminal, plain lines every 2 s when stderr is a log).
    gray : bool
        Yield single-channel images (what detection needs; saves a conversion).
    warn : bool
        Also issue :class:`VideoWarning` for each message (callers that report
        :attr:`messages_` themselves turn this off).
    position : int
        Line of the progress bar, so that videos read at the same time keep their own.

    Attributes (after iteration)
    ----------------------------
    frames_read_ : int
    truncated_ : bool
        The file ended before the frame count its container declares.
    dropped_frames_ : list[(int, int)]
        Gaps in the timestamps (see :func:`dropped_frames`).
    timestamp_source_ : str
        ``"sidecar"`` or ``"container"``.
    luma_ : bool
        Gray frames are the decoder's luma plane (no BGR round trip).
    messages_ : list[str]
        Human-readable notes (truncation, dropped frames).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        timestamps: str | Path | None = "auto",
        progress: bool | None = None,
        gray: bool = False,
        warn: bool = True,
        position: int = 0,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise VisionError(f"video {self.path} not found")
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            capture.release()
            raise VisionError(
                f"{self.path}: cannot be opened as a video (corrupt, truncated before its index, "
                "or a codec this OpenCV build lacks); re-export it as MJPG .avi or mp4"
            )
        self.fps = float(capture.get(cv2.CAP_PROP_FPS)) or None
        self.frame_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        self.image_size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        capture.release()
        if timestamps == "auto":
            candidate = sidecar_path(self.path)
            timestamps = candidate if candidate.is_file() else None
        self.sidecar = None if timestamps is None else Path(timestamps)
        self.sidecar_times = None if self.sidecar is None else read_timestamps_csv(self.sidecar)
        self.progress = progress
        self.gray = gray
        self.warn = warn
        self.position = position

    def _open(self) -> tuple[cv2.VideoCapture, bool, np.ndarray | None]:
        """The capture, whether it yields the decoder's luma plane directly, and the first
        frame if it was already read to find out.

        For gray output, asking FFmpeg not to convert to BGR hands over the luma (Y) plane
        of YUV codecs such as MJPG and MPEG-4: 1.5 ms less per 1080p frame than decoding to
        BGR and converting back.  Codecs whose raw frames are not a plain luma plane are
        reopened with the usual BGR conversion.
        """
        if self.gray:
            capture = cv2.VideoCapture(str(self.path))
            if capture.isOpened() and capture.set(cv2.CAP_PROP_CONVERT_RGB, 0):
                try:
                    with quiet_opencv():
                        ok, probe = capture.read()
                except cv2.error:
                    ok, probe = False, None
                width, height = self.image_size
                if ok and probe is not None and probe.ndim == 2 and probe.shape == (height, width):
                    return capture, True, probe
            capture.release()
        return cv2.VideoCapture(str(self.path)), False, None

    def __iter__(self) -> Iterator[Frame]:
        capture, self.luma_, pending = self._open()
        if not capture.isOpened():
            raise VisionError(f"{self.path}: cannot be opened as a video")
        show = self.progress
        if show is None:
            show = self.frame_count > 600
        bar = None
        if show:
            from gaitsam.progress import Progress

            # One line per video: redrawn on a terminal, plain lines every 2 s in a log.
            bar = Progress(f"{self.path.name} frames", self.frame_count or None, stream=sys.stderr)
        self.frames_read_ = 0
        self.truncated_ = False
        self.messages_: list[str] = []
        self.timestamp_source_ = "sidecar" if self.sidecar_times is not None else "container"
        times: list[float] = []
        try:
            while True:
                if pending is not None:
                    ok, image, pending = True, pending, None
                else:
                    try:
                        if self.luma_:
                            with quiet_opencv():
                                ok, image = capture.read()
                        else:
                            ok, image = capture.read()
                    except cv2.error:
                        ok = False
                if not ok or image is None:
                    break
                index = self.frames_read_
                if self.sidecar_times is not None:
                    if index >= len(self.sidecar_times):
                        raise VisionError(
                            f"{self.sidecar}: has {len(self.sidecar_times)} timestamps but {self.path} has more "
                            "frames; the sidecar belongs to another recording"
                        )
                    t = float(self.sidecar_times[index])
                else:
                    t = float(capture.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
                    if times and t <= times[-1]:  # some containers report no time: fall back on fps
                        t = index / (self.fps or 30.0)
                times.append(t)
                self.frames_read_ += 1
                if bar is not None:
                    bar.advance()
                if self.gray and image.ndim == 3:
                    image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                yield Frame(index, t, image)
        finally:
            capture.release()
            if bar is not None:
                bar.close()
        self._finish(np.asarray(times))

    def _finish(self, times: np.ndarray) -> None:
        if self.frame_count > 0 and self.frames_read_ < self.frame_count:
            self.truncated_ = True
            self.messages_.append(
                f"{self.path}: truncated: the container declares {self.frame_count} frames but only "
                f"{self.frames_read_} could be decoded; keeping those {self.frames_read_}"
            )
        if self.sidecar_times is not None and not self.truncated_ and self.frames_read_ != len(self.sidecar_times):
            self.messages_.append(
                f"{self.sidecar}: {len(self.sidecar_times)} timestamps for {self.frames_read_} decoded frames"
            )
        self.dropped_frames_ = dropped_frames(times, self.fps)
        if self.dropped_frames_:
            missing = sum(n for _, n in self.dropped_frames_)
            first = ", ".join(f"{n} before frame {i}" for i, n in self.dropped_frames_[:5])
            self.messages_.append(
                f"{self.path}: {missing} dropped frame(s) in {len(self.dropped_frames_)} gap(s) ({first})"
            )
        if self.warn:
            for message in self.messages_:
                warnings.warn(message, VideoWarning, stacklevel=3)
