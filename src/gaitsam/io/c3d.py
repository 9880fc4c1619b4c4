"""C3D motion-capture files, read through ezc3d.

C3D stores marker trajectories (``POINT``), analog channels (force plates, EMG:
``ANALOG``) and gait events (``EVENT``) with their own rates.  Vicon and pyCGM2
also store model outputs (joint angles, forces, moments, powers) as "points"; the
groups ``POINT:ANGLES``/``FORCES``/``MOMENTS``/``POWERS`` say which.  Marker
points are converted to metres from ``POINT:UNITS``; the model outputs keep
their own units (``POINT:ANGLE_UNITS`` etc.), listed per point in
:attr:`C3dData.point_units`.

Invalid samples (negative residual) are NaN, as ezc3d returns them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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
    return group[key]["value"] if key in group else default


def _labels(group: dict, count: int) -> list[str]:
    # More than 255 labels continue in LABELS2, LABELS3...
    labels = list(_values(group, "LABELS", []))
    k = 2
    while f"LABELS{k}" in group:
        labels += list(_values(group, f"LABELS{k}"))
        k += 1
    labels = [str(x).strip() for x in labels[:count]]
    return labels + [f"unlabelled_{i}" for i in range(len(labels), count)]


def read_c3d(path: str | Path) -> C3dData:
    """Read a C3D file with ezc3d.

    Raises :class:`C3dError` naming the file for a missing or unreadable file and for a
    ``POINT:UNITS`` that is not a length.
    """
    import ezc3d  # imported here: only C3D users pay for it

    path = Path(path)
    if not path.is_file():
        raise C3dError(f"{path}: file not found")
    try:
        c3d = ezc3d.c3d(str(path))
    except (RuntimeError, ValueError, OSError) as e:
        raise C3dError(f"{path}: not a readable C3D file ({e})") from None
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
