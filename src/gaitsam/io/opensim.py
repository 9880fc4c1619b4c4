"""OpenSim ``.mot`` / ``.sto`` motion files.

The layout OpenSim's ``Storage`` reads and writes::

    Coordinates              <- a name line
    version=1
    nRows=211
    nColumns=24              <- counts the time column
    inDegrees=yes
    <free text lines>
    endheader
    time<TAB>pelvis_tilt<TAB>...
    0.5<TAB>4.76<TAB>...

Columns are matched by name, never by position.  With ``inDegrees=yes`` the
angular coordinates are in degrees while translations stay in metres (OpenSim's
convention).  gaitsam keeps OpenSim's coordinate signs inside the program, so
reading and writing coordinates changes units only (DESIGN.md, Conventions).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.conventions import COORDINATE_NAMES, N_DOF, coordinates_from_degrees, coordinates_to_degrees
from gaitsam.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)


class MotFileError(ValueError):
    """A ``.mot``/``.sto`` file that cannot be read; the message names the file and line."""


@dataclass
class MotionTable:
    """The content of a ``.mot``/``.sto`` file.

    Attributes
    ----------
    time : (N,) array
        The ``time`` column (s).
    columns : list of str
        The other column names, in file order.
    data : (N, M) array
        The values of ``columns``, as printed (degrees when ``in_degrees``).
    in_degrees : bool
        The header's ``inDegrees`` flag.
    header : dict
        ``name`` (the first line), every ``key=value`` line (values as text) and
        ``comments`` (the other header lines).
    """

    time: np.ndarray
    columns: list[str]
    data: np.ndarray
    in_degrees: bool
    header: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        """The values of column ``name`` (``KeyError`` naming the available ones)."""
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise KeyError(f"no column {name!r}; columns are {self.columns}") from None


def read_mot(path: str | Path) -> MotionTable:
    """Read an OpenSim ``.mot``/``.sto`` file.

    Raises :class:`MotFileError` naming the file and line for a missing
    ``endheader``, a header count (``nRows``/``nColumns``) that disagrees with the
    table, a row with the wrong number of values or a non-number, and times that
    do not increase.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MotFileError(f"{path}: file not found") from None
    lines = text.splitlines()
    try:
        end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    except StopIteration:
        raise MotFileError(
            f"{path}: no 'endheader' line; an OpenSim motion file has a header ending with 'endheader'"
        ) from None

    header: dict = {"comments": []}
    for i, raw in enumerate(lines[:end]):
        line = raw.strip()
        if "=" in line:
            key, value = line.split("=", 1)
            header[key.strip()] = value.strip()
        elif i == 0:
            header["name"] = line
        elif line:
            header["comments"].append(line)

    label_index = end + 1
    while label_index < len(lines) and not lines[label_index].strip():
        label_index += 1
    if label_index >= len(lines):
        raise MotFileError(f"{path}: line {end + 2}: no column labels after 'endheader'")
    labels = _split(lines[label_index])
    if not labels or labels[0].lower() != "time":
        raise MotFileError(f"{path}: line {label_index + 1}: the first column must be 'time', found {labels[:1]}")
    duplicated = sorted({c for c in labels if labels.count(c) > 1})
    if duplicated:
        raise MotFileError(f"{path}: line {label_index + 1}: duplicated column names {duplicated}")

    rows: list[list[float]] = []
    row_lines: list[int] = []
    for k in range(label_index + 1, len(lines)):
        line = lines[k]
        if not line.strip():
            continue
        fields = _split(line)
        if len(fields) != len(labels):
            raise MotFileError(
                f"{path}: line {k + 1}: {len(fields)} values for {len(labels)} columns; "
                "every row needs one value per column label"
            )
        try:
            rows.append([float(v) for v in fields])
        except ValueError as e:
            raise MotFileError(f"{path}: line {k + 1}: not a number ({e})") from None
        row_lines.append(k + 1)
    if not rows:
        raise MotFileError(f"{path}: line {label_index + 2}: the table has no rows")
    table = np.asarray(rows, dtype=float)

    _check_count(path, header, "nRows", len(rows), lines)
    _check_count(path, header, "nColumns", len(labels), lines)
    time = table[:, 0]
    not_increasing = np.flatnonzero(np.diff(time) <= 0.0)
    if not_increasing.size:
        k = not_increasing[0] + 1
        raise MotFileError(
            f"{path}: line {row_lines[k]}: time {float(time[k])!r} does not increase from the previous row "
            f"({float(time[k - 1])!r}); times must be strictly increasing"
        )
    in_degrees = str(header.get("inDegrees", "no")).strip().lower() in ("yes", "true", "1")
    return MotionTable(time=time, columns=labels[1:], data=table[:, 1:], in_degrees=in_degrees, header=header)


def _split(line: str) -> list[str]:
    # OpenSim writes tabs; hand-edited files often use spaces.
    return line.strip().split("\t") if "\t" in line else line.split()


def _check_count(path: Path, header: dict, key: str, actual: int, lines: list[str]) -> None:
    if key not in header:
        return
    line_no = next(i + 1 for i, line in enumerate(lines) if line.strip().startswith(key))
    try:
        declared = int(header[key])
    except ValueError:
        raise MotFileError(f"{path}: line {line_no}: {key}={header[key]!r} is not a whole number") from None
    if declared != actual:
        raise MotFileError(
            f"{path}: line {line_no}: {key}={declared} but the table has {actual}; fix the header to {key}={actual}"
        )


def write_mot(
    path: str | Path,
    time: np.ndarray,
    columns: Sequence[str],
    data: np.ndarray,
    in_degrees: bool = True,
    name: str = "gaitsam",
    *,
    digits: int = 12,
) -> Path:
    """Write an OpenSim ``.mot``/``.sto`` file atomically.

    Parameters
    ----------
    time : (N,) array
        Strictly increasing times (s).
    columns : sequence of str
        Column names (without ``time``).
    data : (N, M) array
        Values, already in the units the ``inDegrees`` flag announces.
    in_degrees : bool
        Written as ``inDegrees=yes|no``; no conversion happens here.
    name : str
        The header's first line.
    digits : int
        Significant digits printed (``%.{digits}g``); 17 reads back bit-identical.
    """
    time = np.asarray(time, dtype=float).reshape(-1)
    data = np.asarray(data, dtype=float)
    columns = list(columns)
    if data.ndim != 2 or data.shape != (time.size, len(columns)):
        raise ValueError(f"{path}: data has shape {data.shape}, expected ({time.size}, {len(columns)})")
    if any(not c or "\t" in c or " " in c for c in columns) or "time" in columns:
        raise ValueError(f"{path}: column names must be non-empty words without spaces, tabs or 'time'")
    if time.size and np.any(np.diff(time) <= 0):
        raise ValueError(f"{path}: time must be strictly increasing")
    fmt = f"%.{digits}g"
    out = [
        name.strip() or "gaitsam",
        "version=1",
        f"nRows={time.size}",
        f"nColumns={len(columns) + 1}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
        "endheader",
        "\t".join(["time", *columns]),
    ]
    table = np.column_stack([time, data]) if time.size else np.zeros((0, len(columns) + 1))
    out.extend("\t".join(fmt % v for v in row) for row in table.tolist())
    return atomic_write_text(path, "\n".join(out) + "\n")


def read_coordinates(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read the 18 gaitsam coordinates from a ``.mot`` file.

    Returns
    -------
    t : (N,) array
        Time (s).
    q : (N, 18) array
        Coordinates in gaitsam order (:data:`~gaitsam.conventions.COORDINATE_NAMES`),
        SI (rad, m), OpenSim signs.  Angular columns are converted from degrees when
        the file says ``inDegrees=yes``; pelvis translations stay in metres.
        A coordinate absent from the file is NaN.  OpenSim 4 state columns
        (``/jointset/<joint>/<coordinate>/value``) are recognised; speeds are not read.
    missing : list of str
        The coordinates absent from the file.

    Columns the model does not have (``mtp_angle_r``, ``lumbar_*``...) are ignored
    and reported in the log at INFO level.
    """
    table = read_mot(path)
    q = np.full((table.time.size, N_DOF), np.nan)
    missing: list[str] = []
    used: set[str] = set()
    for i, coordinate in enumerate(COORDINATE_NAMES):
        column = _coordinate_column(table.columns, coordinate)
        if column is None:
            missing.append(coordinate)
            continue
        q[:, i] = table.column(column)
        used.add(column)
    if table.in_degrees:
        q = coordinates_from_degrees(q)
    ignored = [c for c in table.columns if c not in used]
    if ignored:
        logger.info("%s: ignored columns not in the 18-DoF model: %s", path, ", ".join(ignored))
    if missing:
        logger.info("%s: coordinates absent from the file (NaN): %s", path, ", ".join(missing))
    return table.time.copy(), q, missing


def _coordinate_column(columns: list[str], coordinate: str) -> str | None:
    """The column holding ``coordinate``: its plain name (``.mot``) or, in OpenSim 4 state
    files, a path ending in ``/<coordinate>/value`` (e.g. ``/jointset/hip_r/hip_flexion_r/value``)."""
    if coordinate in columns:
        return coordinate
    matches = [c for c in columns if c.endswith(f"/{coordinate}/value")]
    return matches[0] if len(matches) == 1 else None


def write_coordinates(path: str | Path, t: np.ndarray, q: np.ndarray, *, name: str = "Coordinates") -> Path:
    """Write ``q`` (N, 18) in gaitsam order and SI as an OpenSim ``.mot`` with
    ``inDegrees=yes`` (angles in degrees, translations in metres, OpenSim signs)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != N_DOF:
        raise ValueError(f"{path}: q has shape {q.shape}, expected (N, {N_DOF}) in gaitsam order")
    return write_mot(path, t, COORDINATE_NAMES, coordinates_to_degrees(q), in_degrees=True, name=name)
