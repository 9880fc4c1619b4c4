"""The session appender: the raw streams of a live session, on disk as they arrive.

A live session is written in the session format of ``docs/file-formats.md``, so that a
Ctrl-C, a crash or a power cut leaves a folder that ``gaitsam info`` accepts and
``gaitsam run --method batch`` reprocesses:

- ``subject.toml`` and the CSV headers are written first; ``session.toml`` is written
  (atomically) once every stream has rows on disk, so a folder without it never looks
  like a session; it is rewritten at the end with the run's summary.
- Rows are appended every ``flush_interval_s`` and forced to disk (``fsync``) every
  ``fsync_interval_s``; what a crash can lose is what arrived since the last append,
  what a power cut can lose is what arrived since the last ``fsync``.
- **Every write ends on a whole page, every page ends a line.**  Rows are packed into
  pages of the file system's page size, and the last row of each page is padded with
  spaces (which the CSV reader strips) so that the page ends with its newline.  The
  kernel writes a file page by page: a process killed in the middle of a write, or a
  power cut, leaves a file that stops at a page boundary, hence after a complete row.
  A torn row could otherwise look complete (a number cut short).
- IMU samples go to ``imu_<unit>.csv`` in their stream's order; camera frames go to
  ``markers.csv`` in time order as the sequencer releases them.  The ``frame`` column
  numbers the captures in time order (:class:`CaptureIndexer`): frames of different
  cameras within 2 ms of each other are one capture, as synchronised cameras' are, and
  a frame in which no marker was seen keeps its number (a capture without rows).  A late frame (one that
  arrived after a later frame was released) goes to ``markers_late.csv``, and an IMU
  sample not later than its predecessor to ``imu_<unit>_rejected.csv``: kept, outside
  the session's own files.  At a clean end the late frames are merged into
  ``markers.csv`` (rewritten atomically, in time order).
- ``live.json`` holds the run's counts and timings (atomic, rewritten every few seconds).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import tomli_w

from gaitsam.conventions import ACC_UNITS, GYRO_UNITS, pose_from_position_quat, pose_to_position_quat
from gaitsam.io.atomic import atomic_write_text
from gaitsam.session import (
    IMU_COLUMNS,
    MARKER_COLUMNS,
    MARKERS_FILE,
    SESSION_FILE,
    SUBJECT_FILE,
    CameraFrame,
    MarkerObservations,
    Session,
)

PAGE_SIZE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
LATE_MARKERS_FILE = "markers_late.csv"
LIVE_FILE = "live.json"


CAPTURE_TOLERANCE_S = 0.008
"""Frames of different cameras closer than this to a capture's first frame share its index:
half a period of 60 Hz cameras, so that two free-running cameras' frames a few milliseconds
apart are one capture, as the simulator numbers them (the EKF steps once per capture, and
the batch smoother puts one node per capture)."""


class CaptureIndexer:
    """Capture indices for camera frames given in time order.

    Each camera's own frame counter cannot be the session's ``frame`` column: two
    free-running cameras start apart and drop different frames, while the column must
    increase with time across cameras.  A frame joins the current capture when it is
    within :data:`CAPTURE_TOLERANCE_S` of the capture's first frame and the capture has
    no frame of its camera yet; otherwise it opens the next capture.
    """

    def __init__(self, tolerance_s: float = CAPTURE_TOLERANCE_S) -> None:
        self.tolerance_s = float(tolerance_s)
        self.index = -1
        self._first_t = -np.inf
        self._cameras: set[str] = set()

    def __call__(self, camera: str, t: float) -> int:
        if t - self._first_t > self.tolerance_s or camera in self._cameras:
            self.index += 1
            self._first_t = float(t)
            self._cameras = set()
        self._cameras.add(camera)
        return self.index


def _imu_file(unit: str) -> str:
    return f"imu_{unit}.csv"


def _rejected_file(unit: str) -> str:
    return f"imu_{unit}_rejected.csv"


class PageAlignedAppender:
    """Append whole lines to a new file so that every write ends on a page boundary.

    Lines are packed into pages of ``page_size`` bytes; the last line of each page is
    padded with spaces before its newline to fill the page.  A line longer than a page
    starts a page and is padded to the next boundary (its inside is then not protected).

    Parameters
    ----------
    path : path
        Created; an existing file is an error (a live session never overwrites).
    header : str
        First line (without newline).
    """

    def __init__(self, path: str | Path, header: str, *, page_size: int = PAGE_SIZE) -> None:
        self.path = Path(path)
        self.page_size = int(page_size)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o666)  # the umask applies
        self._lines: list[bytes] = [header.encode("utf-8")]
        self.rows_written = 0
        self._rows_pending = 0
        self.bytes_written = 0
        self._dirty = False

    def append(self, line: str) -> None:
        """Queue one row (no newline); it reaches the file at the next :meth:`flush`."""
        self._lines.append(line.encode("utf-8"))
        self._rows_pending += 1

    @property
    def pending(self) -> int:
        return self._rows_pending

    def flush(self) -> None:
        """Write the queued lines as whole pages, in one ``write``."""
        if not self._lines:
            return
        data = _pack_pages(self._lines, self.page_size)
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.bytes_written += len(data)
        self.rows_written += self._rows_pending
        self._rows_pending = 0
        self._lines = []
        self._dirty = True

    def sync(self) -> None:
        """Force what was written to disk."""
        if self._dirty:
            os.fsync(self._fd)
            self._dirty = False

    def close(self) -> None:
        self.flush()
        self.sync()
        os.close(self._fd)


def _pack_pages(lines: list[bytes], page_size: int) -> bytes:
    """Lines joined with newlines into whole pages; each page's last line padded with spaces."""
    out = bytearray()
    page = bytearray()
    for line in lines:
        if page and len(page) + len(line) + 1 > page_size:
            out += _pad(page, page_size)
            page = bytearray()
        page += line + b"\n"
    if page:
        out += _pad(page, page_size)
    return bytes(out)


def _pad(page: bytearray, page_size: int) -> bytearray:
    missing = (-len(page)) % page_size
    if missing:
        # Spaces before the page's final newline: the last row ends with them.
        page[-1:-1] = b" " * missing
    return page


def format_imu_row(t: float, acc: np.ndarray, gyro: np.ndarray) -> str:
    """One ``imu_<unit>.csv`` row, floats in their shortest round-trip form."""
    return ",".join(repr(float(v)) for v in (t, *acc, *gyro))


def format_marker_rows(obs: MarkerObservations) -> list[str]:
    """The ``markers.csv`` rows of some observations (empty optional fields for NaN).

    Each column becomes Python numbers in one ``tolist`` call: converting value by value
    (a numpy scalar, then ``float``) was most of the live loop's recording cost.
    """
    n = len(obs)
    t, frame, marker_id = obs.t.tolist(), obs.frame.tolist(), obs.marker_id.tolist()
    camera, unit, role = (np.asarray(a).astype(str).tolist() for a in (obs.camera, obs.unit, obs.role))
    pose = np.column_stack([obs.position, obs.quaternion]).astype(float).tolist()
    optional = np.column_stack(
        [obs.reproj_error, obs.alt_position, obs.alt_quaternion, obs.alt_reproj_error, obs.corners.reshape(n, 8)]
    )
    optional = optional.astype(float).tolist()
    rows = []
    for i in range(n):
        fields = [repr(float(t[i])), str(int(frame[i])), camera[i], unit[i], role[i], str(int(marker_id[i]))]
        fields += [repr(v) for v in pose[i]]
        fields += ["" if v != v else repr(v) for v in optional[i]]
        rows.append(",".join(fields))
    return rows


class SessionRecorder:
    """Append a live session's raw streams to a new session folder (module docstring).

    Parameters
    ----------
    folder : path
        The session folder; it must not exist (a live session never overwrites one).
    header : Session
        The session's subject, units, cameras, clock offset and metadata, with empty
        streams (:func:`gaitsam.live.config.session_header`).
    flush_interval_s, fsync_interval_s : float
        How often rows are appended and forced to disk (wall clock).
    """

    def __init__(
        self,
        folder: str | Path,
        header: Session,
        *,
        flush_interval_s: float = 0.25,
        fsync_interval_s: float = 1.0,
    ) -> None:
        self.folder = Path(folder)
        if self.folder.exists():
            raise FileExistsError(
                f"{self.folder} exists; a live session is written into a new folder (give another [session] folder "
                "or --out)"
            )
        self.header = header
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = float(fsync_interval_s)
        self.folder.mkdir(parents=True)
        header.subject.save(self.folder / SUBJECT_FILE)
        # The camera poses exactly as session.toml will hold them.
        self._camera_poses = {
            name: None if pose is None else pose_to_position_quat(np.asarray(pose, dtype=float))
            for name, pose in header.cameras.items()
        }
        self._imu = {u: PageAlignedAppender(self.folder / _imu_file(u), ",".join(IMU_COLUMNS)) for u in header.imu}
        self._markers = PageAlignedAppender(self.folder / MARKERS_FILE, ",".join(MARKER_COLUMNS))
        self._late: PageAlignedAppender | None = None
        self._rejected: dict[str, PageAlignedAppender] = {}
        _sync_directory(self.folder)
        self._last_flush: float | None = None
        self._last_sync: float | None = None
        self.session_written = False
        self.late_frames = 0
        self._indexer = CaptureIndexer()
        self.closed = False

    def header_as_recorded(self) -> Session:
        """The header as it reads back from the session files (subject file, camera poses).

        Subject placements are stored as positions and quaternions, and so are the
        camera poses; read back, they differ from the in-memory originals in the last
        bits.  The live estimator is built from this version, so that an offline
        estimator on the recorded session takes every decision (a flip resolved, a knee
        guard) exactly as the live one did.
        """
        from gaitsam.subject import Subject

        h = self.header
        cameras = {
            name: None if pose is None else pose_from_position_quat(*pose) for name, pose in self._camera_poses.items()
        }
        return Session(
            imu=h.imu,
            markers=h.markers,
            subject=Subject.load(self.folder / SUBJECT_FILE),
            metadata=dict(h.metadata),
            belt_speed=h.belt_speed,
            cameras=cameras,
            imu_to_camera_offset=h.imu_to_camera_offset,
        )

    # ------------------------------------------------------------------ rows
    def add_imu(self, unit: str, t: float, acc: np.ndarray, gyro: np.ndarray, *, rejected: bool = False) -> None:
        """One IMU sample; ``rejected`` ones (not later than the previous) go to the side file."""
        line = format_imu_row(t, acc, gyro)
        if rejected:
            if unit not in self._rejected:
                self._rejected[unit] = PageAlignedAppender(self.folder / _rejected_file(unit), ",".join(IMU_COLUMNS))
            self._rejected[unit].append(line)
        else:
            self._imu[unit].append(line)

    def add_frame(self, frame: CameraFrame, *, late: bool = False) -> CameraFrame:
        """One camera frame: its capture index, and its marker rows to ``markers.csv`` or the late file.

        Frames come in time order (as the sequencer releases them), except ``late`` ones,
        whose capture index is provisional until :func:`merge_late_markers` renumbers all.
        Returns the frame as recorded (its rows' ``frame`` is the capture index), which is
        what the estimator gets, so that it sees what the recorded session holds.
        """
        capture = self._late_index if late else self._indexer(frame.camera, frame.t)
        if not len(frame.observations):
            return frame
        obs = frame.observations.select(slice(None))
        obs.frame = np.full(len(obs), capture, dtype=np.int64)
        frame = CameraFrame(t=frame.t, camera=frame.camera, observations=obs)
        rows = format_marker_rows(obs)
        if late:
            if self._late is None:
                self._late = PageAlignedAppender(self.folder / LATE_MARKERS_FILE, ",".join(MARKER_COLUMNS))
            self.late_frames += 1
            for row in rows:
                self._late.append(row)
        else:
            for row in rows:
                self._markers.append(row)
        return frame

    # ------------------------------------------------------------------ disk
    @property
    def _late_index(self) -> int:
        return max(self._indexer.index, 0)

    def _appenders(self) -> list[PageAlignedAppender]:
        out = [*self._imu.values(), self._markers, *self._rejected.values()]
        return out + ([self._late] if self._late is not None else [])

    def tick(self, now: float, metadata: dict | None = None) -> None:
        """Append and sync when their intervals have passed (``now``: a monotonic wall clock)."""
        if self._last_flush is None:
            self._last_flush = self._last_sync = now
        if now - self._last_flush >= self.flush_interval_s:
            self.flush()
            self._last_flush = now
            if not self.session_written and self._has_every_stream():
                self.write_session_toml(metadata or {})
        if now - self._last_sync >= self.fsync_interval_s:
            self.sync()
            self._last_sync = now

    def flush(self) -> None:
        for appender in self._appenders():
            appender.flush()

    def sync(self) -> None:
        for appender in self._appenders():
            appender.sync()

    def _has_every_stream(self) -> bool:
        return all(a.rows_written > 0 for a in self._imu.values()) and self._markers.rows_written > 0

    def rows_written(self) -> dict[str, int]:
        out = {_imu_file(u): a.rows_written for u, a in self._imu.items()}
        out[MARKERS_FILE] = self._markers.rows_written
        if self._late is not None:
            out[LATE_MARKERS_FILE] = self._late.rows_written
        out.update({_rejected_file(u): a.rows_written for u, a in self._rejected.items()})
        return out

    def write_session_toml(self, metadata: dict) -> None:
        """``session.toml`` (atomically): the header, the file list and ``metadata`` in ``[session]``."""
        h = self.header
        session = {k: v for k, v in {**h.metadata, **metadata}.items() if v is not None}
        session.setdefault("name", self.folder.name)
        session["subject"] = SUBJECT_FILE
        doc: dict = {
            "session": session,
            "units": {"names": list(h.imu)},
            "streams": {
                "markers": MARKERS_FILE,
                "acc_units": ACC_UNITS,
                "gyro_units": GYRO_UNITS,
                "imu": {u: _imu_file(u) for u in h.imu},
            },
        }
        if h.belt_speed is not None:
            doc["treadmill"] = {"belt_speed": float(h.belt_speed)}
        if self._camera_poses:
            doc["cameras"] = {}
            for cam, pose in self._camera_poses.items():
                doc["cameras"][cam] = (
                    {} if pose is None else {"position": pose[0].tolist(), "quaternion": pose[1].tolist()}
                )
        if h.imu_to_camera_offset is not None:
            doc["clock"] = {"imu_to_camera_offset": float(h.imu_to_camera_offset)}
        atomic_write_text(self.folder / SESSION_FILE, tomli_w.dumps(doc))
        self.session_written = True

    def write_live_json(self, summary: dict) -> None:
        atomic_write_text(self.folder / LIVE_FILE, json.dumps(summary, indent=1, default=_json_default) + "\n")

    def close(self, metadata: dict, summary: dict) -> None:
        """Final append and sync, ``session.toml`` with ``metadata``, late frames merged, ``live.json``."""
        if self.closed:
            return
        for appender in self._appenders():
            appender.close()
        self.write_session_toml(metadata)
        if self._late is not None and self._late.rows_written:
            merge_late_markers(self.folder)
        self.write_live_json(summary)
        _sync_directory(self.folder)
        self.closed = True


def merge_late_markers(folder: str | Path) -> int:
    """Merge ``markers_late.csv`` into ``markers.csv`` (time order, captures renumbered, atomic).

    Returns the rows merged.  The late file is removed once ``markers.csv`` holds its rows.
    """
    from gaitsam.io.tables import read_csv

    folder = Path(folder)
    late_path = folder / LATE_MARKERS_FILE
    main = read_csv(folder / MARKERS_FILE)
    late = read_csv(late_path)
    t_col, frame_col, camera_col = (main.header.index(c) for c in ("t", "frame", "camera"))
    rows = sorted(main.rows + late.rows, key=lambda r: float(r[t_col]))  # stable: a frame's rows stay together
    indexer = CaptureIndexer()
    previous = None
    capture = 0
    for row in rows:
        frame = (row[camera_col], row[t_col])
        if frame != previous:
            capture = indexer(row[camera_col], float(row[t_col]))
            previous = frame
        row[frame_col] = str(capture)
    text = ",".join(main.header) + "\n" + "".join(",".join(r) + "\n" for r in rows)
    atomic_write_text(folder / MARKERS_FILE, text)
    late_path.unlink()
    return len(late.rows)


def _sync_directory(folder: Path) -> None:
    """fsync a folder, so that the files created in it survive a power cut."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _json_default(value):
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
