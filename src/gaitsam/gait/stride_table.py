"""Tables of cycle-normalised strides: one row per variable per stride.

The layout of the shipped controls file (the FGDI / Fukuchi 2018 table): columns
``SessionID, Side, VariableName, Dim, StrideID`` and ``GCpc_0 … GCpc_100`` (the
101 cycle points, degrees); any other column is carried along and ignored.
Side is ``L``/``R``; variables are named by :data:`gaitsam.gait.variables.TABLE_KEYS`.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.gait.normalise import CLINICAL_POINTS
from gaitsam.gait.variables import GAIT_VARIABLES, TABLE_KEYS

ID_COLUMNS = ("SessionID", "Side", "VariableName", "Dim", "StrideID")
POINT_COLUMNS = tuple(f"GCpc_{i}" for i in range(CLINICAL_POINTS))
_KEY_TO_VARIABLE = {v: k for k, v in TABLE_KEYS.items()}


class StrideTableError(ValueError):
    """A stride table that cannot be read; the message names the file, row and fix."""


@dataclass
class StrideKinematics:
    """The gait variables of one stride of one side, cycle-normalised, in degrees."""

    session: str
    side: str  # "r" or "l"
    stride: str
    variables: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.session, self.side, self.stride)


def read_stride_table(path: str | Path) -> list[StrideKinematics]:
    """Read a stride table; strides are returned in file order."""
    from gaitsam.io.files import InputFileError, read_text

    path = Path(path)
    try:
        text = read_text(path, what="stride table", encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such stride table") from None
    except InputFileError as e:
        raise StrideTableError(str(e)) from None
    try:
        return _read_rows(path, csv.DictReader(io.StringIO(text, newline="")))
    except csv.Error as e:
        raise StrideTableError(f"{path}: not a readable CSV table ({e})") from None


def _read_rows(path: Path, reader: csv.DictReader) -> list[StrideKinematics]:
    header = reader.fieldnames or []
    missing = [c for c in (*ID_COLUMNS, *POINT_COLUMNS) if c not in header]
    if missing:
        shown = missing[:6] + (["…"] if len(missing) > 6 else [])
        raise StrideTableError(
            f"{path}: missing columns {shown}; expected {list(ID_COLUMNS)} and GCpc_0…GCpc_100 "
            "(one row per variable per stride)"
        )
    strides: dict[tuple[str, str, str], StrideKinematics] = {}
    for row_no, row in enumerate(reader, start=2):
        if None in row or any(v is None for v in row.values()):
            n = len(row.get(None, [])) + sum(v is not None for k, v in row.items() if k is not None)
            raise StrideTableError(
                f"{path}, row {row_no}: {n} fields but the header has {len(header)}; every row needs one "
                "field per column"
            )
        side = row["Side"].strip().upper()
        if side not in ("L", "R"):
            raise StrideTableError(f"{path}, row {row_no}: Side is {row['Side']!r}; expected L or R")
        try:
            key = (row["VariableName"].strip(), int(float(row["Dim"])))
        except (ValueError, OverflowError) as e:
            raise StrideTableError(f"{path}, row {row_no}: Dim {row['Dim']!r} is not an integer") from e
        name = _KEY_TO_VARIABLE.get(key)
        if name is None:
            continue  # a variable the GDI does not use (e.g. knee varus)
        try:
            values = np.array([float(row[c]) for c in POINT_COLUMNS])
        except ValueError as e:
            raise StrideTableError(f"{path}, row {row_no}: a cycle point is not a number ({e})") from e
        if not np.isfinite(values).all():
            k = int(np.flatnonzero(~np.isfinite(values))[0])
            raise StrideTableError(
                f"{path}, row {row_no}: {POINT_COLUMNS[k]} is {values[k]}; every cycle point needs a value (degrees)"
            )
        sid = (row["SessionID"].strip(), side.lower(), row["StrideID"].strip())
        stride = strides.setdefault(sid, StrideKinematics(*sid))
        if name in stride.variables:
            raise StrideTableError(f"{path}, row {row_no}: {key} appears twice for stride {sid}")
        stride.variables[name] = values
    if not strides:
        raise StrideTableError(f"{path}: no rows with GDI variables {sorted(TABLE_KEYS.values())}")
    return list(strides.values())


def stride_table_csv(strides: list[StrideKinematics]) -> str:
    """CSV text of strides in the table layout (101 points; other sizes are resampled)."""
    from gaitsam.gait.normalise import resample_cycle

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([*ID_COLUMNS, *POINT_COLUMNS])
    for s in strides:
        for name in GAIT_VARIABLES:
            if name not in s.variables:
                continue
            var, dim = TABLE_KEYS[name]
            curve = resample_cycle(s.variables[name], CLINICAL_POINTS)
            writer.writerow([s.session, s.side.upper(), var, dim, s.stride, *(f"{x:.4f}" for x in curve)])
    return buf.getvalue()
