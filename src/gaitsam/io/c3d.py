"""C3D motion-capture files, read through ezc3d.

C3D stores marker trajectories (``POINT``), analog channels (force plates, EMG:
``ANALOG``) and gait events (``EVENT``) with their own rates.  Vicon and pyCGM2
also store model outputs (joint angles, forces, moments, powers) as "points"; the
groups ``POINT:ANGLES``/``FORCES``/``MOMENTS``/``POWERS`` say which.  Marker
points are converted to metres from ``POINT:UNITS``; the model outputs keep
their own units (``POINT:ANGLE_UNITS`` etc.), listed per point in
:attr:`C3dData.point_units`.

Invalid samples (negative residual) are NaN, as ezc3d returns them.

A C3D file is checked before ezc3d sees it (:func:`check_c3d`: the header, every
parameter record inside the parameter section, the point and analog counts against
the parameters, and a data section as long as the header says: a truncated file is
refused instead of giving fewer frames), and ezc3d then reads it in a child process
(:mod:`gaitsam.io.c3d_child`), so that a corruption the checks miss can crash or hang
only the child: gaitsam reports the file as unreadable and goes on.
"""

from __future__ import annotations

import atexit
import os
import struct
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam.io.files import InputFileError, read_bytes

LENGTH_TO_METRES = {"mm": 1e-3, "cm": 1e-2, "dm": 1e-1, "m": 1.0}

_MODEL_OUTPUT_GROUPS = {
    "ANGLES": "ANGLE_UNITS",
    "FORCES": "FORCE_UNITS",
    "MOMENTS": "MOMENT_UNITS",
    "POWERS": "POWER_UNITS",
}
_DEFAULT_MODEL_UNITS = {"ANGLES": "deg", "FORCES": "N", "MOMENTS": "Nmm", "POWERS": "W"}
# Motion Analysis writes the event kind and side in the context field ("LHS", "RTO").
_CODED_EVENTS = {"HS": "Foot Strike", "FS": "Foot Strike", "TO": "Foot Off", "FO": "Foot Off"}


class C3dError(ValueError):
    """A C3D file that cannot be read as gaitsam needs it; the message names the file and field."""


@dataclass
class C3dEvent:
    """One gait event.

    Attributes
    ----------
    label : str
        ``"Foot Strike"``, ``"Foot Off"`` or the file's own label.
    context : str
        The file's context field as written (``"Left"``, ``"Right"``, ``"General"``,
        ``"LHS"``...).
    side : str
        ``"left"``, ``"right"`` or ``""`` (general).
    time : float
        Seconds from the start of the capture (the frame-1 instant), as C3D defines it.
    """

    label: str
    context: str
    side: str
    time: float


@dataclass
class C3dData:
    """The content of a C3D file, in SI for the markers.

    Attributes
    ----------
    point_labels : list of str
    points : (N, P, 3) array
        Markers in metres (``point_units[i] == "m"``); model outputs in their own units.
    point_units : list of str
        Unit of each point: ``"m"`` for markers, e.g. ``"deg"`` for angles.
    point_rate : float
        Hz.
    first_frame : int
        C3D frame number (1-based, as the capture software shows it) of ``points[0]``.
    point_time : (N,) array
        Time of each frame from the start of the capture (s): ``(first_frame - 1 + i) / point_rate``.
    analog_labels, analog_units : list of str
    analogs : (N_a, A) array
        Analog channels as ezc3d returns them (scaled to ``analog_units``).
    analog_rate : float
        Hz (0 when the file has no analogs).
    events : list of C3dEvent
        Sorted by time.
    source : Path
    """

    point_labels: list[str]
    points: np.ndarray
    point_units: list[str]
    point_rate: float
    first_frame: int
    analog_labels: list[str]
    analogs: np.ndarray
    analog_units: list[str]
    analog_rate: float
    events: list[C3dEvent] = field(default_factory=list)
    source: Path | None = None

    @property
    def n_frames(self) -> int:
        return self.points.shape[0]

    @property
    def point_time(self) -> np.ndarray:
        return (self.first_frame - 1 + np.arange(self.n_frames)) / self.point_rate

    @property
    def marker_labels(self) -> list[str]:
        """Labels of the points that are markers (in metres)."""
        return [label for label, unit in zip(self.point_labels, self.point_units) if unit == "m"]

    def point(self, label: str) -> np.ndarray:
        """``(N, 3)`` trajectory of the point ``label``; a ``Subject:`` prefix may be omitted."""
        if label in self.point_labels:
            return self.points[:, self.point_labels.index(label)]
        matches = [i for i, name in enumerate(self.point_labels) if name.split(":")[-1] == label]
        if len(matches) == 1:
            return self.points[:, matches[0]]
        raise KeyError(f"{self.source}: no point {label!r} (or several); labels are {self.point_labels}")

    def events_of(self, label: str, side: str) -> np.ndarray:
        """Sorted times of the events with ``label`` on ``side`` (``"left"``/``"right"``)."""
        return np.array(sorted(e.time for e in self.events if e.label == label and e.side == side))


def _values(group: dict, key: str, default=None):
    """A parameter's values; ``default`` when it is absent or holds no value (a parameter of 0 elements)."""
    value = group.get(key, {}).get("value") if isinstance(group, dict) else None
    if value is None or (hasattr(value, "__len__") and len(value) == 0):
        return default
    return value


def _labels(group: dict, count: int) -> list[str]:
    # More than 255 labels continue in LABELS2, LABELS3...
    labels = list(_values(group, "LABELS", []))
    k = 2
    while f"LABELS{k}" in group:
        labels += list(_values(group, f"LABELS{k}"))
        k += 1
    labels = [str(x).strip() for x in labels[:count]]
    return labels + [f"unlabelled_{i}" for i in range(len(labels), count)]


# =========================================================================== structure
BLOCK_BYTES = 512
PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}
MAX_PARAMETERS = 20000
"""More parameter records than any lab writes: a loop in the next-record offsets."""


@dataclass
class C3dLayout:
    """What the header and parameter section of a C3D file say, checked for consistency."""

    processor: str
    points: int
    analogs_per_frame: int
    analog_samples_per_frame: int
    first_frame: int
    frames: int
    float_data: bool
    data_start: int
    data_bytes: int
    groups: dict[int, str] = field(default_factory=dict)
    parameters: dict[tuple[str, str], tuple[int, list[int], bytes]] = field(default_factory=dict)


def check_c3d(path: str | Path, data: bytes | None = None) -> C3dLayout:
    """Check the structure of a C3D file without ezc3d; raises :class:`C3dError` naming what is wrong.

    Checked: the header (magic byte, parameter pointer, processor type), every
    parameter record (name, element size, dimensions and data inside its record and
    the parameter section; groups that exist), ``POINT:USED`` and ``ANALOG:USED``
    against the header, and a data section as long as the header's frames need.
    """
    path = Path(path)
    data = read_bytes(path, what="C3D file") if data is None else data
    size = len(data)

    def fail(message: str) -> C3dError:
        return C3dError(f"{path}: {message}")

    if size < 2 * BLOCK_BYTES:
        raise fail(f"{size} bytes, shorter than a C3D header and parameter block (1024): truncated or not a C3D file")
    if data[1] != 0x50:
        raise fail(f"byte 2 is {data[1]}, not 80 (0x50): not a C3D file")
    start = (data[0] - 1) * BLOCK_BYTES
    if data[0] < 2 or start + 4 > size:
        raise fail(f"the header puts the parameters at block {data[0]}, outside the file")
    n_blocks, processor = data[start + 2], data[start + 3]
    if processor not in PROCESSORS:
        raise fail(f"processor type {processor} (parameter byte 4) is not 84 (Intel), 85 (DEC) or 86 (MIPS)")
    big = processor == 86
    end = start + n_blocks * BLOCK_BYTES
    if n_blocks == 0 or end > size:
        raise fail(f"the parameter section ({n_blocks} blocks) runs past the end of the file ({size} bytes): truncated")

    def word(k: int) -> int:  # the header's 16-bit words, 0-based
        return struct.unpack_from(">H" if big else "<H", data, 2 * k)[0]

    layout = C3dLayout(
        processor=PROCESSORS[processor],
        points=word(1),
        analogs_per_frame=word(2),
        analog_samples_per_frame=word(9),
        first_frame=word(3),
        frames=word(4) - word(3) + 1,
        float_data=_header_float(data, 12, processor) < 0,
        data_start=(word(8) - 1) * BLOCK_BYTES,
        data_bytes=0,
    )
    _walk_parameters(data, start + 4, end, big, layout, fail)
    used = _parameter_int(layout, "POINT", "USED", big)
    if used is not None and used != layout.points:
        raise fail(f"the header says {layout.points} points per frame but POINT:USED = {used}: inconsistent")
    frames_parameter = _parameter_int(layout, "POINT", "FRAMES", big)
    if frames_parameter is not None and frames_parameter > 65535 and layout.frames == 65535 - layout.first_frame + 1:
        layout.frames = frames_parameter  # more frames than the 16-bit header word holds
    if layout.frames < 1 and (layout.points or layout.analogs_per_frame):
        raise fail(f"the header's last frame ({word(4)}) comes before its first ({word(3)})")
    if layout.analog_samples_per_frame and layout.analogs_per_frame % layout.analog_samples_per_frame:
        raise fail(
            f"{layout.analogs_per_frame} analog values per frame is not a multiple of "
            f"{layout.analog_samples_per_frame} samples per frame"
        )
    analog_used = _parameter_int(layout, "ANALOG", "USED", big)
    if analog_used is not None and layout.analog_samples_per_frame:
        if analog_used * layout.analog_samples_per_frame != layout.analogs_per_frame:
            raise fail(
                f"ANALOG:USED = {analog_used} channels × {layout.analog_samples_per_frame} samples does not make "
                f"the header's {layout.analogs_per_frame} analog values per frame: inconsistent"
            )
    if layout.data_start < end and (layout.points or layout.analogs_per_frame):
        raise fail(f"the data section (block {word(8)}) starts inside the parameter section")
    per_frame = (4 * layout.points + layout.analogs_per_frame) * (4 if layout.float_data else 2)
    layout.data_bytes = max(layout.frames, 0) * per_frame
    if layout.data_start + layout.data_bytes > size:
        held = max(0, size - layout.data_start) // per_frame if per_frame else 0
        raise fail(
            f"the file holds {held} of the {layout.frames} frames its header announces "
            f"({size} bytes of {layout.data_start + layout.data_bytes}): truncated; export it again"
        )
    return layout


def _header_float(data: bytes, offset: int, processor: int) -> float:
    raw = data[offset : offset + 4]
    if processor == 86:
        return struct.unpack(">f", raw)[0]
    if processor == 85:  # DEC F-float: 16-bit words swapped, exponent bias 128 (a quarter of the IEEE reading)
        return struct.unpack("<f", bytes((raw[2], raw[3], raw[0], raw[1])))[0] / 4.0
    return struct.unpack("<f", raw)[0]


def _walk_parameters(data: bytes, offset: int, end: int, big: bool, layout: C3dLayout, fail) -> None:
    records = []
    for _ in range(MAX_PARAMETERS):
        if offset + 2 > end:
            break
        name_length, group = struct.unpack_from("bb", data, offset)
        if name_length == 0:
            break
        name_end = offset + 2 + abs(name_length)
        if name_end + 2 > end:
            raise fail(f"the parameter record at byte {offset} runs past the parameter section")
        name = data[offset + 2 : name_end].decode("latin-1").strip().upper()
        step = struct.unpack_from(">h" if big else "<h", data, name_end)[0]
        record_end = name_end + step if step > 0 else end
        if step < 0 or record_end > end:
            raise fail(f"parameter {name!r}: its next-record offset {step} leaves the parameter section")
        if group < 0:
            layout.groups[-group] = name
        else:
            body = name_end + 2
            if body + 2 > record_end:
                raise fail(f"parameter {name!r} is cut short (its record ends at byte {record_end})")
            element, n_dims = struct.unpack_from("bB", data, body)
            if element not in (-1, 1, 2, 4):
                raise fail(f"parameter {name!r}: element size {element} is not -1, 1, 2 or 4")
            if n_dims > 7:
                raise fail(f"parameter {name!r}: {n_dims} dimensions (C3D allows at most 7)")
            dims = list(data[body + 2 : body + 2 + n_dims])
            n_bytes = abs(element) * int(np.prod(dims, dtype=np.int64)) if n_dims else abs(element)
            values_end = body + 2 + n_dims + n_bytes
            if values_end > record_end:
                raise fail(f"parameter {name!r}: its {n_bytes} bytes of values run past its record")
            records.append((group, name, element, dims, data[body + 2 + n_dims : values_end]))
        if step == 0:
            break
        offset = record_end
    else:
        raise fail(f"more than {MAX_PARAMETERS} parameter records: the next-record offsets loop")
    for group, name, element, dims, values in records:
        if group not in layout.groups:
            raise fail(f"parameter {name!r} belongs to group {group}, which the file does not define")
        layout.parameters[(layout.groups[group], name)] = (element, dims, values)


def _parameter_int(layout: C3dLayout, group: str, name: str, big: bool) -> int | None:
    entry = layout.parameters.get((group, name))
    if entry is None:
        return None
    element, _, values = entry
    if element == 2 and len(values) >= 2:
        return struct.unpack_from(">H" if big else "<H", values)[0]
    if element == 4 and len(values) >= 4:
        value = struct.unpack_from(">f" if big else "<f", values)[0]
        return int(value) if np.isfinite(value) else None
    if element == 1 and values:
        return values[0]
    return None


# =========================================================================== reading
READ_TIMEOUT_S = 120.0
"""Longest ezc3d may take for one file (a 10-minute capture takes seconds)."""


class _ChildReader:
    """One ezc3d child process, started on first use, restarted after a crash or a timeout."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.process: subprocess.Popen | None = None
        self.requests: Connection | None = None
        self.answers: Connection | None = None

    def _start(self) -> None:
        request_r, request_w = os.pipe()
        answer_r, answer_w = os.pipe()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "gaitsam.io.c3d_child", str(request_r), str(answer_w)],
            pass_fds=(request_r, answer_w),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            close_fds=True,
        )
        os.close(request_r)
        os.close(answer_w)
        self.requests = Connection(request_w, readable=False)
        self.answers = Connection(answer_r, writable=False)

    def stop(self) -> None:
        for conn in (self.requests, self.answers):
            if conn is not None:
                conn.close()
        if self.process is not None:
            if self.process.poll() is None:
                self.process.kill()
            self.process.wait()
        self.process = self.requests = self.answers = None

    def read(self, path: Path, timeout_s: float) -> dict[str, Any]:
        with self.lock:
            if self.process is None or self.process.poll() is not None:
                self.stop()
                self._start()
            ready = False
            try:
                self.requests.send(str(path))
                ready = self.answers.poll(timeout_s)
                answer = self.answers.recv() if ready else None
            except (EOFError, OSError):
                answer = None
            if answer is None:
                code = None
                if ready:  # the child closed its end: it died; collect how
                    try:
                        code = self.process.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        code = None
                self.stop()
                if code is None:
                    raise C3dError(f"{path}: ezc3d did not finish reading it within {timeout_s:g} s: a corrupted file")
                how = f"signal {-code}" if code < 0 else f"exit status {code}"
                raise C3dError(f"{path}: ezc3d crashed reading it ({how}): a corrupted C3D file; export it again")
        if "error" in answer:
            raise C3dError(f"{path}: not a readable C3D file ({answer['error']})")
        return answer["ok"]


_READER = _ChildReader()
atexit.register(_READER.stop)


def read_c3d(path: str | Path, *, timeout_s: float = READ_TIMEOUT_S) -> C3dData:
    """Read a C3D file: checked (:func:`check_c3d`), then read by ezc3d in a child process.

    Raises :class:`C3dError` naming the file for a missing, unreadable, inconsistent
    or truncated file (or one that crashes or hangs ezc3d), and for a ``POINT:UNITS``
    that is not a length.
    """
    path = Path(path)
    try:
        check_c3d(path)
    except FileNotFoundError:
        raise C3dError(f"{path}: file not found") from None
    except InputFileError as e:
        raise C3dError(str(e)) from None
    c3d = _READER.read(path, timeout_s)
    try:
        return _c3d_data(path, c3d)
    except C3dError:
        raise
    except (IndexError, KeyError, TypeError, ValueError, OverflowError) as e:  # a parameter of the wrong shape
        raise C3dError(
            f"{path}: a parameter has an unusable value ({type(e).__name__}: {e}); check POINT, ANALOG and EVENT "
            "in a C3D editor (Mokka) or export the file again"
        ) from None


def _c3d_data(path: Path, c3d: dict) -> C3dData:
    """The parts of an ezc3d reading gaitsam uses, in SI for the markers."""
    parameters = c3d["parameters"]
    point = parameters["POINT"]
    raw = np.asarray(c3d["data"]["points"], dtype=float)  # (4, P, N), homogeneous
    n_points = raw.shape[1]
    labels = _labels(point, n_points)
    length_unit = str(_values(point, "UNITS", ["mm"])[0]).strip().lower() if n_points else "m"
    if length_unit not in LENGTH_TO_METRES:
        raise C3dError(f"{path}: POINT:UNITS = {length_unit!r} is not a length unit ({sorted(LENGTH_TO_METRES)})")

    units = ["m"] * n_points
    for group, unit_key in _MODEL_OUTPUT_GROUPS.items():
        unit = str(_values(point, unit_key, [_DEFAULT_MODEL_UNITS[group]])[0]).strip()
        for name in _values(point, group, []):
            if name.strip() in labels:
                units[labels.index(name.strip())] = unit
    points = raw[:3].transpose(2, 1, 0).copy()  # (N, P, 3)
    is_marker = np.array([u == "m" for u in units], dtype=bool)
    points[:, is_marker] *= LENGTH_TO_METRES[length_unit]

    header = c3d["header"]
    point_rate = float(_values(point, "RATE", [header["points"]["frame_rate"]])[0])
    analog = parameters.get("ANALOG", {})
    analogs = np.asarray(c3d["data"]["analogs"], dtype=float)
    analogs = analogs[0].T.copy() if analogs.size else np.zeros((0, 0))
    n_analogs = analogs.shape[1]
    analog_rate = float(_values(analog, "RATE", [header["analogs"]["frame_rate"]])[0]) if n_analogs else 0.0
    analog_units = [str(u).strip() for u in _values(analog, "UNITS", [])][:n_analogs]
    analog_units += [""] * (n_analogs - len(analog_units))

    return C3dData(
        point_labels=labels,
        points=points,
        point_units=units,
        point_rate=point_rate,
        first_frame=int(header["points"]["first_frame"]) + 1,  # ezc3d counts from 0
        analog_labels=_labels(analog, n_analogs) if n_analogs else [],
        analogs=analogs,
        analog_units=analog_units,
        analog_rate=analog_rate,
        events=_events(parameters.get("EVENT", {})),
        source=path,
    )


def _events(group: dict) -> list[C3dEvent]:
    if "TIMES" not in group:
        return []
    times = np.asarray(_values(group, "TIMES"), dtype=float).reshape(2, -1)
    n = int(np.asarray(_values(group, "USED", [times.shape[1]])).ravel()[0])
    labels = [str(x).strip() for x in _values(group, "LABELS", [])] + [""] * n
    contexts = [str(x).strip() for x in _values(group, "CONTEXTS", [])] + [""] * n
    events = []
    for i in range(min(n, times.shape[1])):
        # TIMES holds (minutes, seconds) per event.
        time = 60.0 * times[0, i] + times[1, i]
        label, context = labels[i], contexts[i]
        lower = context.lower()
        side = "left" if lower.startswith("left") else "right" if lower.startswith("right") else ""
        code = context.upper()
        if len(code) == 3 and code[0] in "LR" and code[1:] in _CODED_EVENTS:
            side = "left" if code[0] == "L" else "right"
            label = label or _CODED_EVENTS[code[1:]]
        events.append(C3dEvent(label=label, context=context, side=side, time=float(time)))
    return sorted(events, key=lambda e: e.time)
