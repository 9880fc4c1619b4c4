"""Plain comma-separated tables with a header line, for gaitsam's session streams.

The session CSVs (``docs/file-formats.md``) are deliberately simple: one header
line of column names, then one line per row, fields separated by commas, no
quoting, ``.`` as decimal mark.  Floats are written with Python's shortest
round-trip representation, so what is written reads back bit-identical, and a
missing optional value is an empty field (read back as NaN).

Reading keeps each row's 1-based line number in the file, so every error can
name the line a person has to open and fix.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.io.atomic import atomic_write_text
from gaitsam.io.files import read_text

MAX_REPORTED_ROWS = 5
"""How many offending rows a problem lists before it says "and N more"."""


def format_floats(values: np.ndarray, *, nan_as_empty: bool = False) -> list[str]:
    """Shortest round-trip text of each float (``repr``); NaN as ``""`` when asked."""
    out = [repr(v) for v in np.asarray(values, dtype=float).ravel().tolist()]
    if nan_as_empty:
        out = ["" if s == "nan" else s for s in out]
    return out


def format_ints(values: np.ndarray) -> list[str]:
    return [str(v) for v in np.asarray(values, dtype=np.int64).ravel().tolist()]


def write_csv(path: str | Path, header: Sequence[str], columns: Sequence[Sequence[str]]) -> Path:
    """Write already-formatted columns (lists of equal length) under ``header``, atomically."""
    if len(header) != len(columns):
        raise ValueError(f"{path}: {len(header)} column names for {len(columns)} columns")
    n = {len(c) for c in columns}
    if len(n) > 1:
        raise ValueError(f"{path}: columns of unequal length {sorted(n)}")
    for name, col in zip(header, columns):
        bad = [v for v in col if "," in v or "\n" in v]
        if bad:
            raise ValueError(f"{path}: column {name} holds {bad[0]!r}; commas and newlines are not allowed")
    lines = [",".join(header)]
    lines.extend(",".join(fields) for fields in zip(*columns))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def describe_rows(lines: Sequence[int]) -> str:
    """``"line 5"`` / ``"lines 5, 9, 12 and 40 more"`` for the first few offending lines."""
    lines = list(lines)
    shown = ", ".join(str(n) for n in lines[:MAX_REPORTED_ROWS])
    more = len(lines) - MAX_REPORTED_ROWS
    word = "line" if len(lines) == 1 else "lines"
    return f"{word} {shown}" + (f" and {more} more" if more > 0 else "")


@dataclass
class CsvTable:
    """A CSV file read as text: header names, rows of fields and their line numbers.

    ``problems`` collects what was wrong with the layout itself (ragged or blank
    lines); such rows are dropped from ``rows``.
    """

    path: Path
    header: list[str]
    rows: list[list[str]]
    lines: np.ndarray
    problems: list[str] = field(default_factory=list)
    _columns: list[tuple[str, ...]] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.rows)

    def _text(self, name: str) -> tuple[str, ...]:
        if self._columns is None:
            self._columns = list(zip(*self.rows)) if self.rows else [() for _ in self.header]
        return self._columns[self.header.index(name)]

    def text_column(self, name: str) -> np.ndarray:
        return np.array(self._text(name), dtype=str)

    def float_column(self, name: str, *, required: bool, problems: list[str]) -> np.ndarray:
        """Column ``name`` as float64.

        Unparseable text is a problem; an empty field or NaN is a problem only when
        ``required`` (otherwise it reads as NaN).  Problems are appended to ``problems``.
        """
        text = self._text(name)
        try:
            # Python's float() on a list is several times faster than numpy's str→float cast.
            values = np.fromiter(map(float, [v or "nan" for v in text]), dtype=float, count=len(text))
        except ValueError:
            values = np.full(len(text), np.nan)
            bad = []
            for i, v in enumerate(text):
                try:
                    values[i] = float(v or "nan")
                except ValueError:
                    bad.append(i)
            problems.append(
                f"{self.path}: {describe_rows(self.lines[bad])}: column {name} is not a number "
                f"(e.g. {text[bad[0]]!r}); write plain decimal numbers"
            )
        if required:
            missing = np.flatnonzero(~np.isfinite(values))
            if missing.size:
                problems.append(
                    f"{self.path}: {describe_rows(self.lines[missing])}: column {name} is empty, NaN or "
                    "infinite; it is required in every row — fill it in or delete the row"
                )
        return values

    def int_column(self, name: str, problems: list[str]) -> np.ndarray:
        values = self.float_column(name, required=True, problems=problems)
        finite = np.isfinite(values)
        not_int = np.flatnonzero(finite & (values != np.round(values)))
        if not_int.size:
            problems.append(f"{self.path}: {describe_rows(self.lines[not_int])}: column {name} must be a whole number")
        return np.where(finite, np.round(values), -1).astype(np.int64)


def read_csv(path: str | Path) -> CsvTable:
    """Read a gaitsam CSV; raises ``FileNotFoundError`` when the file is absent.

    A path that is not a regular file (a FIFO, a device, a folder), a file too large or
    not UTF-8 text is an :class:`~gaitsam.io.files.InputFileError` naming it.
    """
    path = Path(path)
    text = read_text(path, what="table", encoding="utf-8-sig")
    all_lines = text.splitlines()
    while all_lines and not all_lines[-1].strip():
        all_lines.pop()
    problems: list[str] = []
    if not all_lines:
        return CsvTable(path, [], [], np.zeros(0, dtype=np.int64), [f"{path}: line 1: the file is empty"])
    header = [h.strip() for h in all_lines[0].split(",")]
    rows: list[list[str]] = []
    lines: list[int] = []
    ragged: list[int] = []
    blank: list[int] = []
    for k, line in enumerate(all_lines[1:], start=2):
        if not line.strip():
            blank.append(k)
            continue
        fields = line.split(",")
        if " " in line or "\t" in line:  # hand-edited files: tolerate spaces around fields
            fields = [f.strip() for f in fields]
        if len(fields) != len(header):
            ragged.append(k)
            continue
        rows.append(fields)
        lines.append(k)
    if blank:
        problems.append(f"{path}: {describe_rows(blank)}: blank line inside the table; delete it")
    if ragged:
        problems.append(
            f"{path}: {describe_rows(ragged)}: wrong number of fields (the header has {len(header)}); "
            "every row needs one field per column, empty fields allowed"
        )
    return CsvTable(path, header, rows, np.asarray(lines, dtype=np.int64), problems)


def is_finite_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
