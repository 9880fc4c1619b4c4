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
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.io.atomic import atomic_write_text
from gaitsam.io.files import InputFileError, regular_file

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
class _Numbers:
    """A column converted to float64 as it was read: the values (NaN where empty or not a
    number), and the rows whose text is not a number with the first such text."""

    values: np.ndarray
    bad: np.ndarray
    first_bad: str | None


@dataclass
class CsvTable:
    """A CSV file read column by column: header names, each column's text (or its numbers,
    for the columns read as numbers), and each row's line number in the file.

    ``problems`` collects what was wrong with the layout itself (ragged or blank
    lines); such rows are dropped.
    """

    path: Path
    header: list[str]
    columns: dict[str, Sequence[str]]
    lines: np.ndarray
    problems: list[str] = field(default_factory=list)
    numbers: dict[str, _Numbers] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.lines.size)

    @property
    def rows(self) -> list[list[str]]:
        """Each row's fields as text (only for a table read without number columns)."""
        if self.numbers:
            raise ValueError(f"{self.path}: columns {sorted(self.numbers)} were read as numbers, not text")
        return [list(r) for r in zip(*(self.columns[h] for h in self.header))] if self.header else []

    def _text(self, name: str) -> Sequence[str]:
        if name in self.numbers:
            raise ValueError(f"{self.path}: column {name} was read as numbers, not text")
        return self.columns[name]

    def text_column(self, name: str) -> np.ndarray:
        return np.asarray(self._text(name), dtype=str)

    def float_column(self, name: str, *, required: bool, problems: list[str]) -> np.ndarray:
        """Column ``name`` as float64.

        Unparseable text is a problem; an empty field or NaN is a problem only when
        ``required`` (otherwise it reads as NaN).  Problems are appended to ``problems``.
        """
        read = self.numbers.get(name) or _to_numbers(self._text(name))
        values = read.values
        if read.bad.size:
            problems.append(
                f"{self.path}: {describe_rows(self.lines[read.bad])}: column {name} is not a number "
                f"(e.g. {read.first_bad!r}); write plain decimal numbers"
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


def _to_numbers(text: Sequence[str]) -> _Numbers:
    """Text fields as float64: an empty field is NaN, a field that is not a number is NaN and bad."""
    try:
        # Python's float() on a list is several times faster than numpy's str→float cast.
        values = np.fromiter(map(float, [v or "nan" for v in text]), dtype=float, count=len(text))
        return _Numbers(values, np.zeros(0, dtype=np.int64), None)
    except ValueError:
        values = np.full(len(text), np.nan)
        bad = []
        for i, v in enumerate(text):
            try:
                values[i] = float(v or "nan")
            except ValueError:
                bad.append(i)
        return _Numbers(values, np.asarray(bad, dtype=np.int64), text[bad[0]])


READ_BLOCK_BYTES = 1 << 20
"""Bytes of a table decoded and split at a time: a long session's ``markers.csv`` never
sits in memory as text, only its columns as numbers."""

ROWS_PER_BLOCK = 4096
"""Rows split into fields before their columns are converted (and their text freed)."""


def _text_lines(path: Path, encoding: str):
    """The lines of a text file (as ``str.splitlines`` cuts them), decoded block by block.

    A block ends after a newline, so a line (and a ``\\r\\n``) never straddles two; a
    byte that is not ``encoding`` is an :class:`InputFileError` naming its line.
    """
    with open(regular_file(path, what="table"), "rb") as f:
        newlines_before, offset, rest, first = 0, 0, b"", True
        while True:
            block = f.read(READ_BLOCK_BYTES)
            if block:
                data = rest + block
                cut = data.rfind(b"\n") + 1
                if cut == 0:  # no line ends in this block yet
                    rest = data
                    continue
                data, rest = data[:cut], data[cut:]
            else:
                data, rest = rest, b""
            if data:
                try:
                    text = data.decode(encoding if first else encoding.removesuffix("-sig"))
                except UnicodeDecodeError as e:
                    line = newlines_before + data[: e.start].count(b"\n") + 1
                    raise InputFileError(
                        f"{path}: line {line}: not a {encoding.split('-sig')[0].upper()} text file "
                        f"(byte {offset + e.start}); save it as plain UTF-8 text"
                    ) from None
                first = False
                newlines_before += data.count(b"\n")
                offset += len(data)
                yield from text.splitlines()
            if not block:
                return


class _Growing:
    """A 1-D array filled a block at a time, its capacity grown by doubling: one buffer per
    column instead of a piece per block, so that nothing freed is left pinned in the heap."""

    def __init__(self, dtype: type, capacity: int) -> None:
        self.buffer = np.empty(max(capacity, 1), dtype=dtype)
        self.size = 0

    def extend(self, values: np.ndarray) -> None:
        end = self.size + values.size
        if end > self.buffer.size:
            grown = np.empty(max(end, 2 * self.buffer.size), dtype=self.buffer.dtype)
            grown[: self.size] = self.buffer[: self.size]
            self.buffer = grown
        self.buffer[self.size : end] = values
        self.size = end

    def result(self) -> np.ndarray:
        """The values (the buffer itself when full, else a copy of its filled part)."""
        return self.buffer if self.size == self.buffer.size else self.buffer[: self.size].copy()


def read_csv(path: str | Path, *, number_columns: Collection[str] = ()) -> CsvTable:
    """Read a gaitsam CSV; raises ``FileNotFoundError`` when the file is absent.

    The columns named in ``number_columns`` are converted to float64 as the file is read,
    a block at a time (their :meth:`CsvTable.float_column` gives the same values and
    problems as from text), so that a long table costs the memory of its numbers rather
    than of its text; the others are kept as text.  A path that is not a regular file (a
    FIFO, a device, a folder), a file too large or not UTF-8 text is an
    :class:`~gaitsam.io.files.InputFileError` naming it.
    """
    path = Path(path)
    lines_iter = _text_lines(path, "utf-8-sig")
    header_line = next(lines_iter, None)
    header = [h.strip() for h in header_line.split(",")] if header_line is not None else []
    numeric = {i for i, h in enumerate(header) if h in number_columns}
    # Rows expected from the file's size and its header's length (a first guess; buffers grow).
    expected = min(1 << 20, regular_file(path, what="table").stat().st_size // max(1, 2 * len(header_line or "")) + 1)
    values = {i: _Growing(float, expected) for i in numeric}
    bad: dict[int, list[np.ndarray]] = {i: [] for i in numeric}
    first_bad: dict[int, str] = {}
    text: list[list[str]] = [[] for _ in header]
    distinct: list[dict[str, str]] = [{} for _ in header]
    lines = _Growing(np.int64, expected)
    block_lines: list[int] = []
    ragged: list[int] = []
    blank: list[int] = []
    last_content = 1 if header_line is not None and header_line.strip() else 0
    block: list[list[str]] = []

    def flush() -> None:
        if not block:
            return
        for i, column in enumerate(zip(*block)):
            if i in numeric:
                read = _to_numbers(column)
                if read.bad.size:
                    bad[i].append(read.bad + lines.size)
                    first_bad.setdefault(i, read.first_bad)
                values[i].extend(read.values)
            else:
                seen = distinct[i]  # one string object per distinct value (a column of unit names)
                text[i].extend(seen.setdefault(v, v) for v in column)
        # Line numbers as int64, not Python ints: those, kept for the whole read, would pin freed memory.
        lines.extend(np.asarray(block_lines, dtype=np.int64))
        block.clear()
        block_lines.clear()

    for k, line in enumerate(lines_iter, start=2):
        if not line.strip():
            blank.append(k)
            continue
        last_content = k
        fields = line.split(",")
        if " " in line or "\t" in line:  # hand-edited files: tolerate spaces around fields
            fields = [f.strip() for f in fields]
        if len(fields) != len(header):
            ragged.append(k)
            continue
        block.append(fields)
        block_lines.append(k)
        if len(block) >= ROWS_PER_BLOCK:
            flush()
    flush()
    if last_content == 0:
        return CsvTable(path, [], {}, np.zeros(0, dtype=np.int64), [f"{path}: line 1: the file is empty"])
    problems: list[str] = []
    blank = [k for k in blank if k < last_content]  # blank lines at the end of the file are no problem
    if blank:
        problems.append(f"{path}: {describe_rows(blank)}: blank line inside the table; delete it")
    if ragged:
        problems.append(
            f"{path}: {describe_rows(ragged)}: wrong number of fields (the header has {len(header)}); "
            "every row needs one field per column, empty fields allowed"
        )
    columns: dict[str, Sequence[str]] = {}
    numbers: dict[str, _Numbers] = {}
    for i, name in enumerate(header):
        if name in columns or name in numbers:
            continue  # a repeated column name: the first one counts, as header.index() finds it
        if i in numeric:
            rows_bad = np.concatenate([np.zeros(0, dtype=np.int64), *bad[i]])
            numbers[name] = _Numbers(values.pop(i).result(), rows_bad, first_bad.get(i))
        else:
            columns[name] = text[i]
    return CsvTable(path, header, columns, lines.result(), problems, numbers)


def is_finite_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
