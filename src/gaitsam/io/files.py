"""Opening input files safely: regular files only, bounded in size, errors that name the file.

A FIFO given as ``markers.csv`` would block a reader forever, a device such as
``/dev/zero`` would fill the memory, and a folder gives a bare ``IsADirectoryError``.
Every reader of gaitsam opens its input through :func:`regular_file` (or
:func:`read_text` / :func:`read_bytes`), so such an input is refused at once with the
file's name and the fix.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

MAX_INPUT_BYTES = 8 << 30
"""Largest input file read into memory (8 GiB): a 10-minute session is about 0.1 GB."""


class InputFileError(ValueError):
    """An input path that is not a readable regular file; the message names it and the fix."""


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def regular_file(path: str | os.PathLike, *, what: str = "input file", max_bytes: int = MAX_INPUT_BYTES) -> Path:
    """``path`` when it is a regular file of at most ``max_bytes``.

    Raises ``FileNotFoundError`` (with the path) when it is absent, and
    :class:`InputFileError` for a folder, FIFO, device or socket, an unreadable file,
    or one too large.  Symlinks are followed (to a regular file is fine).
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: {what} not found") from None
    except OSError as e:
        raise InputFileError(
            f"{path}: cannot read this {what} ({e.strerror}); check the path and permissions"
        ) from None
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(f"{path}: {_kind(st.st_mode)}, not a regular file; give the path of the {what} itself")
    if st.st_size > max_bytes:
        raise InputFileError(
            f"{path}: {st.st_size / 2**30:.1f} GiB, larger than any {what} gaitsam reads "
            f"({max_bytes / 2**30:.0f} GiB); is this the right file?"
        )
    if not os.access(path, os.R_OK):
        raise InputFileError(f"{path}: not readable (permission denied); check its permissions")
    return path


def read_bytes(path: str | os.PathLike, *, what: str = "input file", max_bytes: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of a regular file (see :func:`regular_file`)."""
    path = regular_file(path, what=what, max_bytes=max_bytes)
    try:
        return path.read_bytes()
    except MemoryError:
        raise InputFileError(f"{path}: not enough memory to read this {what}") from None
    except OSError as e:
        raise InputFileError(f"{path}: cannot read this {what} ({e.strerror or e})") from None


def read_text(
    path: str | os.PathLike,
    *,
    what: str = "input file",
    encoding: str = "utf-8",
    max_bytes: int = MAX_INPUT_BYTES,
) -> str:
    """The text of a regular file; a file that is not valid ``encoding`` names the line.

    ``utf-8-sig`` drops a byte-order mark as spreadsheets write it.
    """
    data = read_bytes(path, what=what, max_bytes=max_bytes)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise InputFileError(
            f"{path}: line {line}: not a {encoding.split('-sig')[0].upper()} text file (byte {e.start}); "
            "save it as plain UTF-8 text"
        ) from None
    except MemoryError:
        raise InputFileError(f"{path}: not enough memory to read this {what}") from None


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file's bytes (read in chunks, any size)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


__all__ = ["MAX_INPUT_BYTES", "InputFileError", "file_sha256", "read_bytes", "read_text", "regular_file"]
