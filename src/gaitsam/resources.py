"""Where the data shipped with gaitsam are: one answer for a checkout and for an installed wheel.

The files live in the repository's top-level ``data/`` (each folder with its licence
and provenance).  A source checkout or editable install reads them there; a wheel
carries the same tree as the package data ``gaitsam/data`` (``setup.py`` maps the
folder in).  Every module that reads shipped data asks :func:`data_path`.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def data_dirs() -> list[Path]:
    """Candidate roots of the shipped data, in order: the checkout's ``data/``, then the wheel's."""
    return [PACKAGE_DIR.parents[1] / "data", PACKAGE_DIR / "data"]


def data_path(relative: str, *, must_exist: bool = True) -> Path:
    """The shipped file or folder ``relative`` (e.g. ``"gdi/Schwartz2008.json"``).

    With ``must_exist=False`` a missing file gives its checkout path, for a module
    constant whose reader reports the missing file itself.

    Raises
    ------
    FileNotFoundError
        Naming every place searched, when no root holds it (``must_exist``).
    """
    for root in data_dirs():
        candidate = root / relative
        if candidate.exists():
            return candidate
    if not must_exist:
        return data_dirs()[0] / relative
    searched = ", ".join(str(root) for root in data_dirs())
    raise FileNotFoundError(
        f"shipped data {relative!r} not found (searched {searched}); reinstall gaitsam, "
        "or pass the file's path explicitly"
    )
