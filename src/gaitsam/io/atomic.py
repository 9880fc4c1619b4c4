"""Safe outputs: atomic writes, no overwriting of what gaitsam did not write, one writer at a time.

Every writer in gaitsam goes through these helpers, and every new command must too.
The rules they enforce:

1. **A file or folder is complete or absent.**  :func:`atomic_write_bytes` /
   :func:`atomic_write_text` write a temporary sibling, flush it to disk and
   ``os.replace`` it over the target (atomic on POSIX).  :func:`atomic_directory`
   builds a folder in a hidden sibling (``.NAME.gaitsam-XXXXXXXX.partial``) and renames
   it into place; an existing folder it replaces is renamed aside first
   (``.NAME.old-PID``) and removed only once the new one is in place.
2. **Nothing gaitsam did not write is deleted or overwritten.**
   :func:`atomic_directory` replaces an existing folder only when it is empty or when
   its ``replaceable`` check says the folder is gaitsam's own (every file in it listed
   by its manifest: :func:`listed_in_manifest`; or a fixed set of names:
   :func:`only_files`).  A file output is refused when it exists unless the user asked
   to overwrite it: commands call :func:`check_new_file` with their ``--overwrite``
   flag *before* doing any work (add the flag with :func:`add_overwrite_argument`), and
   :func:`atomic_write_bytes` with ``overwrite=False`` refuses atomically (the temporary
   file is hard-linked into place, which fails if the target appeared meanwhile).
3. **One writer per output.**  :func:`output_lock` holds an exclusive lock on the
   sibling file ``.NAME.lock`` (``flock``; it records the writer's pid, host, start time
   and command, which the refusal names).  A crashed writer's lock is released by the
   kernel; the next writer that holds the lock removes the stale ``.partial`` folders of
   that output and, if a crash fell between the two renames of a replacement, puts the
   previous folder back.  :func:`atomic_directory` takes the lock itself; the lock is
   re-entrant within one thread, so a command may hold it for a whole estimation and
   still write through :func:`atomic_directory`.
4. **Results are readable by colleagues**: files and folders get the permissions the
   user's umask gives (``mkstemp``/``mkdtemp`` alone would make them private), and a
   replaced file keeps its previous mode.

Every refusal is an :class:`OutputError` naming the path and what to do.

For a new command that writes ``--out FILE``::

    add_overwrite_argument(parser)
    ...
    out = check_new_file(args.out, overwrite=args.overwrite)   # before the work
    ...
    atomic_write_text(out, text)

and for a folder output::

    check_replaceable(out, replaceable=listed_in_manifest("COMPLETE"))   # before the work
    with atomic_directory(out, replaceable=listed_in_manifest("COMPLETE")) as tmp:
        ...  # write into tmp, the manifest last
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
import re
import shutil
import socket
import stat
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

Replaceable = Callable[[Path], "str | None"]
"""A check of an existing folder: why it may not be replaced, or None when it may."""

PARTIAL_SUFFIX = ".partial"
LOCK_SUFFIX = ".lock"


class OutputError(ValueError):
    """An output gaitsam refuses to write; the message names the path and what to do."""


# =========================================================================== permissions
_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where the system allows."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    with _UMASK_LOCK:  # elsewhere: set and restore it (the only portable way to read it)
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def file_mode(existing: Path | None = None) -> int:
    """Mode for a new file: that of the file it replaces, else 0666 masked by the umask."""
    if existing is not None:
        with contextlib.suppress(OSError):
            st = os.stat(existing)
            if stat.S_ISREG(st.st_mode):
                return stat.S_IMODE(st.st_mode)
    return 0o666 & ~current_umask()


def folder_mode() -> int:
    """Mode for a new folder: 0777 masked by the umask."""
    return 0o777 & ~current_umask()


# =========================================================================== files
def add_overwrite_argument(parser, what: str = "the output file") -> None:
    """Add ``--overwrite`` to an argparse parser (the one spelling every command uses)."""
    parser.add_argument("--overwrite", action="store_true", help=f"replace {what} if it exists (refused otherwise)")


def check_new_file(path: str | os.PathLike, *, overwrite: bool, option: str = "--overwrite") -> Path:
    """Refuse to write ``path`` when something is there, unless ``overwrite``; returns the path.

    A folder (or a FIFO, a device) at ``path`` is refused even with ``overwrite``:
    only a regular file is ever replaced.
    """
    path = Path(path)
    if path.is_symlink() or path.exists():
        if not path.is_file() or path.is_symlink():
            raise OutputError(f"{path}: exists and is not a regular file; choose another output path")
        if not overwrite:
            raise OutputError(f"{path}: exists; pass {option} to replace it, or choose another output path")
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically and return the path.

    With ``overwrite=False`` an existing ``path`` is refused (:class:`OutputError`), also
    one that appears while the data are written.
    """
    path = Path(path)
    if not overwrite:
        check_new_file(path, overwrite=False)
    elif path.exists() and not path.is_file():
        raise OutputError(f"{path}: exists and is not a regular file; choose another output path")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), file_mode(path if overwrite else None))
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # fails if path exists: no clobbering, even in a race
            except FileExistsError:
                raise OutputError(f"{path}: appeared while it was being written; nothing was replaced") from None
            os.unlink(tmp)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8", *, overwrite: bool = True) -> Path:
    """Write ``text`` to ``path`` atomically and return the path (see :func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode(encoding), overwrite=overwrite)


# =========================================================================== folders
def folder_files(folder: str | os.PathLike) -> list[str]:
    """Relative POSIX paths of every entry under ``folder`` that is not a folder, dot-files included."""
    folder = Path(folder)
    out = []
    for path in folder.rglob("*"):
        if path.is_symlink() or not path.is_dir():
            out.append(path.relative_to(folder).as_posix())
    return sorted(out)


def listed_in_manifest(manifest_name: str, key: str = "files") -> Replaceable:
    """A ``replaceable`` check: every file of the folder is listed in its JSON manifest.

    The manifest (e.g. a results folder's ``COMPLETE``) maps relative paths under
    ``key``; files it lists that are missing or altered do not matter (they are
    gaitsam's), a file it does not list does: someone else put it there.
    """

    def check(folder: Path) -> str | None:
        manifest = folder / manifest_name
        if not manifest.is_file():
            return f"{folder}: exists and is not a gaitsam output (no {manifest_name} manifest)"
        try:
            listed = set(json.loads(manifest.read_text(encoding="utf-8"))[key])
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            return f"{folder}: its {manifest_name} is not a gaitsam manifest"
        foreign = [f for f in folder_files(folder) if f != manifest_name and f not in listed]
        if foreign:
            return f"{folder}: holds files gaitsam did not write ({_few(foreign)})"
        return None

    return check


def only_files(names: Iterable[str]) -> Replaceable:
    """A ``replaceable`` check: the folder holds only files with these relative paths."""
    allowed = set(names)

    def check(folder: Path) -> str | None:
        foreign = [f for f in folder_files(folder) if f not in allowed]
        if foreign:
            return f"{folder}: holds files gaitsam did not write ({_few(foreign)})"
        return None

    return check


def _few(names: list[str], n: int = 3) -> str:
    shown = ", ".join(names[:n])
    return shown + (f" and {len(names) - n} more" if len(names) > n else "")


def check_replaceable(
    path: str | os.PathLike, *, replaceable: Replaceable | None = None, overwrite: bool = True
) -> Path:
    """Refuse ``path`` as a folder output unless it is absent, empty, or gaitsam's own.

    ``replaceable(path)`` says why an existing, non-empty folder may not be replaced
    (None: it may); without it, only an empty folder is.  ``overwrite=False`` refuses
    any non-empty folder.  Call it before the work, so that a refusal costs nothing.
    """
    path = Path(path)
    if path.name in ("", ".", ".."):  # name the folder itself, not "."
        path = Path(os.path.abspath(path))
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise OutputError(f"{path}: exists and is not a folder; choose another output folder")
    if not path.exists() or not any(path.iterdir()):
        return path
    reason = f"{path}: exists and is not empty" if replaceable is None else replaceable(path)
    if reason is None:
        if overwrite:
            return path
        # gaitsam's own output: say how to replace it, not that it is someone else's.
        raise OutputError(f"{path}: exists (an earlier output of gaitsam); pass --overwrite to replace it")
    raise OutputError(f"{reason}; gaitsam replaces only its own output folders: choose another output folder")


def _partial_pattern(name: str) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(name)}\.gaitsam-[a-z0-9_]{{8}}{re.escape(PARTIAL_SUFFIX)}$")


def _old_pattern(name: str) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(name)}\.old-\d+$")


def clean_stale(path: str | os.PathLike) -> list[Path]:
    """Remove what crashed writers of ``path`` left beside it; call it holding :func:`output_lock`.

    Stale ``.NAME.gaitsam-*.partial`` folders are removed.  A ``.NAME.old-PID`` folder
    is the previous complete output renamed aside by a replacement: when ``path`` is
    missing (the crash fell between the two renames) it is put back, otherwise removed.
    Returns what was removed.
    """
    path = absolute(path)
    if not path.parent.is_dir():
        return []
    partial, old = _partial_pattern(path.name), _old_pattern(path.name)
    removed = []
    for entry in sorted(path.parent.iterdir()):
        if partial.match(entry.name):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
        elif old.match(entry.name):
            if not path.exists():
                os.replace(entry, path)
            else:
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry)
    return removed


@contextlib.contextmanager
def atomic_directory(
    path: str | os.PathLike, *, overwrite: bool = True, replaceable: Replaceable | None = None
) -> Iterator[Path]:
    """Build a folder in a temporary sibling and move it into place on success.

    Yields the temporary folder to write into.  If the body raises, the temporary
    folder is removed and ``path`` is untouched.  On success an existing ``path`` is
    replaced by renaming it aside first, so that at every instant ``path`` is either
    the old complete folder or the new complete one.

    Parameters
    ----------
    path : path
        The folder to create or replace.
    overwrite : bool
        False: refuse any existing, non-empty ``path``.
    replaceable : callable, optional
        Says why an existing, non-empty folder may not be replaced (None: it may), e.g.
        :func:`listed_in_manifest`.  Without it only an empty folder is replaced.

    The whole write holds :func:`output_lock` on ``path``; stale partial folders of
    crashed writers are cleaned first (:func:`clean_stale`).
    """
    path = absolute(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(path):
        clean_stale(path)
        check_replaceable(path, replaceable=replaceable, overwrite=overwrite)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.gaitsam-", suffix=PARTIAL_SUFFIX, dir=path.parent))
        try:
            os.chmod(tmp, folder_mode())
            yield tmp
            # The folder may have changed while the body ran (another program): check again.
            check_replaceable(path, replaceable=replaceable, overwrite=overwrite)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


# =========================================================================== locks
class _Held(threading.local):
    def __init__(self) -> None:
        self.counts: dict[str, int] = {}


_HELD = _Held()


def absolute(path: str | os.PathLike) -> Path:
    """``path`` made absolute and normalised (``.`` and ``..`` folded, symlinks kept)."""
    path = Path(os.path.abspath(path))
    if not path.name:
        raise OutputError(f"{path}: the root folder cannot be an output; choose a folder of your own")
    return path


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file guarding output ``path``: ``.NAME.lock`` beside it."""
    path = absolute(path)
    return path.with_name(f".{path.name}{LOCK_SUFFIX}")


def _describe_holder(lock: Path) -> str:
    try:
        info = json.loads(lock.read_text(encoding="utf-8"))
        command = " ".join(str(c) for c in info.get("command", []))[:120]
        return f"pid {info.get('pid')} on host {info.get('host')}, since {info.get('started')}" + (
            f": {command}" if command else ""
        )
    except (OSError, ValueError, AttributeError):
        return "another process (its lock file is unreadable)"


@contextlib.contextmanager
def output_lock(path: str | os.PathLike, *, what: str = "output") -> Iterator[Path]:
    """Hold the exclusive writer's lock of output ``path`` (a file or folder) for the block.

    Raises :class:`OutputError` naming the other writer (pid, host, start, command)
    when another process holds it.  Re-entrant within one thread.  The lock is a
    ``flock`` on ``.NAME.lock`` beside ``path``: the kernel releases it when its holder
    dies, so a crashed writer never blocks the next one.  On a network file system
    this relies on its lock service (NFS lockd), as any flock does.
    """
    path = absolute(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = lock_path(path)
    key = str(lock.resolve())
    if _HELD.counts.get(key):
        _HELD.counts[key] += 1
        try:
            yield lock
        finally:
            _HELD.counts[key] -= 1
        return
    fd = _acquire(lock, path, what)
    _HELD.counts[key] = 1
    try:
        yield lock
    finally:
        _HELD.counts.pop(key, None)
        # Unlink while holding the lock; a waiter that opened the old file then finds
        # that its inode is no longer the lock's and retries (see _acquire).
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
        os.close(fd)


def _acquire(lock: Path, path: Path, what: str) -> int:
    for _ in range(100):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise OutputError(
                f"{path}: another gaitsam process is writing this {what} ({_describe_holder(lock)}); "
                f"wait for it to finish or choose another output (lock: {lock})"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the holder we waited for unlinked it: start over on the new file
            os.close(fd)
            continue
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "command": [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv else [],
        }
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps(info) + "\n").encode())
        return fd
    raise OutputError(f"{path}: could not take the writer's lock {lock}; remove it if no gaitsam process runs")


__all__ = [
    "OutputError",
    "absolute",
    "add_overwrite_argument",
    "atomic_directory",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_new_file",
    "check_replaceable",
    "clean_stale",
    "current_umask",
    "folder_files",
    "listed_in_manifest",
    "lock_path",
    "only_files",
    "output_lock",
]
