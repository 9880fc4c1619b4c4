"""TRC marker-trajectory files (the text format OpenSim, Mokka and most mocap tools read).

Layout (tab-separated)::

    PathFileType  4  (X/Y/Z)  walk.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    60  60  211  3  mm  60  1  211
    Frame#  Time  heel_r  <tab>  <tab>  heel_l ...
            X1  Y1  Z1  X2  Y2  Z2 ...
    <blank line>
    1  0.5  ...

gaitsam writes positions in R0 (X forward, Y up, Z right), which is also
OpenSim's ground frame, so the files open directly in OpenSim.  A missing sample
(NaN) is an empty field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaitsam.io.atomic import atomic_write_text
from gaitsam.io.c3d import LENGTH_TO_METRES
from gaitsam.io.files import InputFileError, read_text


class TrcFileError(ValueError):
    """A TRC file that cannot be read; the message names the file and line."""


@dataclass
class TrcData:
    """Marker trajectories from a TRC file, in metres.

    Attributes
    ----------
    time : (N,) array
        s.
    frame : (N,) int array
        The ``Frame#`` column.
    markers : dict of str to (N, 3) array
        Positions (m); NaN where the marker was not seen.
    data_rate, camera_rate : float
        Hz, from the header.
    units : str
        The file's length unit (the data are converted to metres).
    """

    time: np.ndarray
    frame: np.ndarray
    markers: dict[str, np.ndarray]
    data_rate: float
    camera_rate: float
    units: str


def write_trc(
    path: str | Path,
    time: np.ndarray,
    markers: dict[str, np.ndarray],
    *,
    units: str = "mm",
    data_rate: float | None = None,
    digits: int = 10,
) -> Path:
    """Write marker trajectories (metres, R0) as a TRC file, atomically.

    Parameters
    ----------
    time : (N,) array
        Strictly increasing times (s).
    markers : dict of str to (N, 3) array
        Positions in metres; NaN rows become empty fields.
    units : str
        Length unit of the file (``mm``, ``cm`` or ``m``); positions are scaled to it.
    data_rate : float, optional
        Written as DataRate/CameraRate; default ``1 / median(dt)``.
    digits : int
        Significant digits printed.
    """
    path = Path(path)
    time = np.asarray(time, dtype=float).reshape(-1)
    if units not in LENGTH_TO_METRES:
        raise ValueError(f"{path}: units must be one of {sorted(LENGTH_TO_METRES)}, got {units!r}")
    if time.size < 1 or np.any(np.diff(time) <= 0):
        raise ValueError(f"{path}: time must be non-empty and strictly increasing")
    names = list(markers)
    if not names:
        raise ValueError(f"{path}: no markers to write")
    for name in names:
        if not name or any(c in name for c in "\t\n"):
            raise ValueError(f"{path}: marker name {name!r} must be non-empty without tabs")
    scale = 1.0 / LENGTH_TO_METRES[units]
    xyz = np.empty((time.size, 3 * len(names)))
    for k, name in enumerate(names):
        p = np.asarray(markers[name], dtype=float)
        if p.shape != (time.size, 3):
            raise ValueError(f"{path}: marker {name} has shape {p.shape}, expected ({time.size}, 3)")
        xyz[:, 3 * k : 3 * k + 3] = p * scale
    if data_rate is None:
        data_rate = 1.0 / float(np.median(np.diff(time))) if time.size > 1 else 1.0
    rate = f"{data_rate:.{digits}g}"
    lines = [
        "\t".join(["PathFileType", "4", "(X/Y/Z)", path.name]),
        "\t".join(
            [
                "DataRate",
                "CameraRate",
                "NumFrames",
                "NumMarkers",
                "Units",
                "OrigDataRate",
                "OrigDataStartFrame",
                "OrigNumFrames",
            ]
        ),
        "\t".join([rate, rate, str(time.size), str(len(names)), units, rate, "1", str(time.size)]),
        "\t".join(["Frame#", "Time", *[f"{n}\t\t" for n in names]]).rstrip("\t"),
        "\t".join(["", "", *[f"{a}{k + 1}" for k in range(len(names)) for a in "XYZ"]]),
        "",
    ]
    fmt = f"%.{digits}g"
    for i, (t, row) in enumerate(zip(time.tolist(), xyz.tolist())):
        values = ["" if v != v else fmt % v for v in row]  # NaN -> empty field
        lines.append("\t".join([str(i + 1), fmt % t, *values]))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_trc(path: str | Path) -> TrcData:
    """Read a TRC file; positions are returned in metres."""
    path = Path(path)
    try:
        lines = read_text(path, what="TRC file", encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise TrcFileError(f"{path}: file not found") from None
    except InputFileError as e:
        raise TrcFileError(str(e)) from None
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise TrcFileError(f"{path}: line 1: not a TRC file (it must start with 'PathFileType')")
    keys = lines[1].split("\t")
    values = lines[2].split("\t")
    header = dict(zip([k.strip() for k in keys], [v.strip() for v in values]))
    try:
        data_rate = float(header["DataRate"])
        camera_rate = float(header.get("CameraRate", data_rate))
        n_frames = int(header["NumFrames"])
        n_markers = int(header["NumMarkers"])
        units = header["Units"].lower()
    except (KeyError, ValueError) as e:
        raise TrcFileError(f"{path}: line 3: header value missing or not a number ({e})") from None
    if units not in LENGTH_TO_METRES:
        raise TrcFileError(f"{path}: line 3: Units = {units!r} is not a length unit")
    names = [n.strip() for n in lines[3].split("\t")[2:] if n.strip()]
    if len(names) != n_markers:
        raise TrcFileError(f"{path}: line 4: {len(names)} marker names but NumMarkers = {n_markers}")
    rows = []
    line_numbers = []
    for k in range(5, len(lines)):
        if not lines[k].strip():
            continue
        fields = lines[k].split("\t")
        fields += [""] * (2 + 3 * n_markers - len(fields))
        if len(fields) > 2 + 3 * n_markers and any(f.strip() for f in fields[2 + 3 * n_markers :]):
            raise TrcFileError(f"{path}: line {k + 1}: more values than 2 + 3 × {n_markers} markers")
        try:
            rows.append([float(f) if f.strip() else np.nan for f in fields[: 2 + 3 * n_markers]])
        except ValueError as e:
            raise TrcFileError(f"{path}: line {k + 1}: not a number ({e})") from None
        line_numbers.append(k + 1)
    table = np.asarray(rows, dtype=float).reshape(-1, 2 + 3 * n_markers)
    if table.shape[0] != n_frames:
        raise TrcFileError(f"{path}: line 3: NumFrames = {n_frames} but the file has {table.shape[0]} rows")
    if not np.isfinite(table[:, :2]).all():
        k = int(np.flatnonzero(~np.isfinite(table[:, :2]).all(axis=1))[0])
        raise TrcFileError(f"{path}: line {line_numbers[k]}: Frame# and Time are required")
    scale = LENGTH_TO_METRES[units]
    markers = {name: table[:, 2 + 3 * k : 5 + 3 * k] * scale for k, name in enumerate(names)}
    return TrcData(
        time=table[:, 1].copy(),
        frame=table[:, 0].astype(np.int64),
        markers=markers,
        data_rate=data_rate,
        camera_rate=camera_rate,
        units=units,
    )
