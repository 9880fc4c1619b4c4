"""Property-based fuzzing of every reader of gaitsam (issue 19, deliverable 7).

Each reader gets a hypothesis strategy that mutates a valid file of its kind
(fields replaced by hostile tokens, lines deleted, duplicated, swapped or cut,
bytes flipped, TOML values replaced by values of another type, tables by scalars)
and a function that reads the result as gaitsam does.  A case passes when the reader
returns a value or raises gaitsam's own error naming the file (or ``--set``); it
fails on any other exception (a traceback for the user), on a hang (more than
``CASE_TIMEOUT_S``) and, for C3D, ezc3d crashing the process (it runs in a child).

Used by ``tests/test_fuzz.py`` (a quick run by default, 10 000 cases per reader in
the ``slow`` run) and by ``scripts/fuzz_readers.py`` (counts as JSON).
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]
CORPUS = Path(__file__).resolve().parent / "corpus"
CASE_TIMEOUT_S = 20.0

NASTY = (
    "",
    " ",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e309",
    "-0",
    "0",
    "1_0",
    "0x10",
    "1,5",
    "true",
    "None",
    "[1, 2]",
    "'quoted'",
    '"',
    "\t",
    "é",
    "\x00",
    "1" * 400,
    "-1",
    "1e-320",
    "999999999999999999999",
    "heel_r",
    "central",
    "cam0",
    "=",
)
"""Tokens that have broken parsers: empty, non-finite, huge, other types, other encodings."""


class Hang(Exception):
    """A case that did not finish in CASE_TIMEOUT_S."""


@contextlib.contextmanager
def time_limit(seconds: float):
    def expired(signum, frame):
        raise Hang(f"no answer after {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def is_clear_error(error: BaseException, names: tuple[str, ...]) -> bool:
    """gaitsam's own error (or a file not found) whose message names one of ``names``."""
    ours = type(error).__module__.split(".")[0] == "gaitsam" or isinstance(error, FileNotFoundError)
    return ours and any(name in str(error) for name in names)


@dataclass
class Outcome:
    kind: str  # "ok", "error" (clear), "traceback", "unclear", "hang"
    detail: str = ""


@dataclass
class Reader:
    """One reader under fuzzing: how to make a case and how to read it."""

    name: str
    strategy: st.SearchStrategy
    read: Callable[[Any, Path], tuple[Any, tuple[str, ...]]]
    """``read(case, folder)``: writes the case under ``folder``, reads it, returns (value, names an error must cite)."""

    def run(self, case: Any) -> Outcome:
        folder = Path(tempfile.mkdtemp(prefix=f"fuzz-{self.name}-"))
        names: tuple[str, ...] = (str(folder),)
        try:
            with time_limit(CASE_TIMEOUT_S):
                try:
                    _, names = self.read(case, folder)
                    return Outcome("ok")
                except _Expected as e:
                    names = e.names
                    error = e.error
                if is_clear_error(error, names):
                    return Outcome("error", str(error).splitlines()[0][:300])
                return Outcome("unclear", f"{type(error).__name__}: {str(error)[:300]}")
        except Hang as e:
            return Outcome("hang", str(e))
        except Exception as e:  # what a user would see as a traceback
            return Outcome("traceback", f"{type(e).__name__}: {str(e)[:300]}")
        finally:
            shutil.rmtree(folder, ignore_errors=True)


class _Expected(Exception):
    """Carries an error raised by the reader together with the names its message must cite."""

    def __init__(self, error: BaseException, names: tuple[str, ...]):
        self.error, self.names = error, names


def expect(names: tuple[str, ...], action: Callable[[], Any]) -> Any:
    """Run a reader: its gaitsam errors (and FileNotFoundError) are outcomes, anything else a traceback."""
    try:
        return action()
    except Hang:
        raise
    except Exception as e:
        if type(e).__module__.split(".")[0] == "gaitsam" or isinstance(e, FileNotFoundError):
            raise _Expected(e, names) from e
        raise


# =========================================================================== text mutations
MUTATIONS = ("field", "delete", "duplicate", "swap", "truncate", "flip", "insert", "header", "blank")
mutation = st.tuples(
    st.sampled_from(MUTATIONS), st.integers(0, 1 << 30), st.integers(0, 1 << 30), st.sampled_from(NASTY)
)
mutations = st.lists(mutation, min_size=1, max_size=4)


def mutate_text(text: str, steps: list[tuple[str, int, int, str]], sep: str = ",") -> str:
    """Apply mutations to a line-oriented table (fields split by ``sep``)."""
    lines = text.splitlines()
    for kind, a, b, token in steps:
        if not lines:
            lines = [token]
        i = a % len(lines)
        if kind == "field":
            fields = lines[i].split(sep)
            fields[b % len(fields)] = token
            lines[i] = sep.join(fields)
        elif kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        elif kind == "swap":
            j = b % len(lines)
            lines[i], lines[j] = lines[j], lines[i]
        elif kind == "truncate":
            joined = "\n".join(lines)
            lines = joined[: b % (len(joined) + 1)].splitlines()
        elif kind == "flip":
            joined = bytearray("\n".join(lines).encode("utf-8", "surrogatepass"))
            if joined:
                joined[b % len(joined)] = a % 256
            lines = joined.decode("utf-8", "replace").splitlines()
        elif kind == "insert":
            lines.insert(i, sep.join([token] * (1 + b % 8)))
        elif kind == "header":
            fields = lines[0].split(sep)
            fields[b % len(fields)] = token
            lines[0] = sep.join(fields)
        elif kind == "blank":
            lines.insert(i, "")
    return "\n".join(lines) + "\n"


# =========================================================================== TOML mutations
toml_scalar = st.one_of(
    st.booleans(),
    st.integers(-(1 << 40), 1 << 40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["no", "yes", "false", "true", "none", "heel_r", "../x.csv", "/etc/passwd", "nan"]),
)
toml_value = st.recursive(
    toml_scalar, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
)
toml_edit = st.tuples(st.sampled_from(("set", "delete", "scalar")), st.integers(0, 1 << 30), toml_value)
toml_edits = st.lists(toml_edit, min_size=1, max_size=4)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for key, value in doc.items():
            out += _paths(value, (*prefix, key))
    return out


def mutate_toml(doc: dict, edits: list[tuple[str, int, Any]], extra_keys: tuple[str, ...] = ()) -> dict:
    """Replace, delete or scalarise values at existing (or a few plausible new) key paths."""
    import copy

    doc = copy.deepcopy(doc)
    for kind, a, value in edits:
        paths = _paths(doc) + [(k,) for k in extra_keys]
        if not paths:
            doc = {"x": value}
            continue
        path = paths[a % len(paths)]
        parent = doc
        for key in path[:-1]:
            parent = parent.setdefault(key, {}) if isinstance(parent, dict) else {}
        if not isinstance(parent, dict):
            continue
        if kind == "delete":
            parent.pop(path[-1], None)
        elif kind == "scalar":
            parent[path[-1]] = value if not isinstance(value, dict | list) else 5
        else:
            parent[path[-1]] = value
    return doc


def toml_text(doc: dict, edits_raw: list[tuple[str, int, int, str]]) -> str:
    """TOML of ``doc``; when it cannot be written (NaN keys...), a mutated text of it."""
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        text = 'x = "unwritable"\n'
    return mutate_text(text, edits_raw, sep=" = ") if edits_raw else text


# =========================================================================== bases
@cache
def base_session() -> Path:
    """A small valid simulated session (2 s, paper2021), saved once per process."""
    from gaitsam.sim.simulate import simulate_session

    folder = Path(tempfile.mkdtemp(prefix="fuzz-base-")) / "walk"
    session = simulate_session("paper2021", duration=2.0, seed=7, name="walk")
    session.truth.sensors = {"sacrum__w_T_unit": session.truth.sensors["sacrum__w_T_unit"]}  # one array: fast
    session.save(folder)
    return folder


@cache
def base_mot() -> str:
    from gaitsam.io.opensim import write_coordinates

    folder = Path(tempfile.mkdtemp(prefix="fuzz-mot-"))
    t = np.arange(20) / 60.0
    q = 0.1 * np.sin(np.outer(t, np.arange(1, 19)))
    q[:, 4] += 0.95
    return write_coordinates(folder / "x.mot", t, q).read_text()


@cache
def base_trc() -> str:
    from gaitsam.io.trc import write_trc

    folder = Path(tempfile.mkdtemp(prefix="fuzz-trc-"))
    t = np.arange(15) / 100.0
    markers = {n: np.column_stack([t + k, np.full_like(t, 0.1 * k), np.cos(t)]) for k, n in enumerate(("A", "B"))}
    return write_trc(folder / "x.trc", t, markers).read_text()


@cache
def base_stride_table() -> str:
    lines = (REPO / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv").read_text().splitlines()
    return "\n".join(lines[:19]) + "\n"  # two strides' worth of rows


@cache
def base_c3d() -> bytes:
    return (CORPUS / "c3d" / "valid_small.c3d").read_bytes()


# =========================================================================== readers
def _read_session(folder: Path) -> tuple[Any, tuple[str, ...]]:
    from gaitsam.checks import check_inputs
    from gaitsam.session import Session

    names = (str(folder),)
    session = expect(names, lambda: Session.load(folder))
    expect(names, lambda: check_inputs(session))
    return session, names


def _session_csv(case: tuple[str, list], folder: Path) -> tuple[Any, tuple[str, ...]]:
    name, steps = case
    session = folder / "walk"
    shutil.copytree(base_session(), session)
    path = session / name
    path.write_text(mutate_text(path.read_text(), steps), encoding="utf-8", errors="surrogateescape")
    return _read_session(session)


def _session_toml(case: tuple[str, list, list], folder: Path) -> tuple[Any, tuple[str, ...]]:
    import tomllib

    name, edits, raw = case
    session = folder / "walk"
    shutil.copytree(base_session(), session)
    path = session / name
    doc = tomllib.loads(path.read_text())
    extra = ("treadmill", "clock", "cameras", "truth", "streams", "units", "session") if name == "session.toml" else ()
    path.write_text(toml_text(mutate_toml(doc, edits, extra), raw), encoding="utf-8", errors="surrogateescape")
    return _read_session(session)


def _c3d(case: tuple[list[tuple[int, int]], int | None], folder: Path) -> tuple[Any, tuple[str, ...]]:
    from gaitsam.io.c3d import read_c3d

    flips, cut = case
    data = bytearray(base_c3d())
    for position, value in flips:
        data[position % len(data)] = value
    if cut is not None:
        data = data[: cut % (len(data) + 1)]
    path = folder / "x.c3d"
    path.write_bytes(bytes(data))
    # A 4.6 kB file reads in milliseconds: 3 s means ezc3d is looping.
    return expect((str(path),), lambda: read_c3d(path, timeout_s=3.0)), (str(path),)


def _mot(steps: list, folder: Path) -> tuple[Any, tuple[str, ...]]:
    from gaitsam.io.opensim import read_coordinates, read_mot

    path = folder / "x.mot"
    path.write_text(mutate_text(base_mot(), steps, sep="\t"), encoding="utf-8", errors="surrogateescape")
    names = (str(path),)
    expect(names, lambda: read_mot(path))
    return expect(names, lambda: read_coordinates(path)), names


def _trc(steps: list, folder: Path) -> tuple[Any, tuple[str, ...]]:
    from gaitsam.io.trc import read_trc

    path = folder / "x.trc"
    path.write_text(mutate_text(base_trc(), steps, sep="\t"), encoding="utf-8", errors="surrogateescape")
    return expect((str(path),), lambda: read_trc(path)), (str(path),)


def _stride_table(steps: list, folder: Path) -> tuple[Any, tuple[str, ...]]:
    from gaitsam.gait.stride_table import read_stride_table

    path = folder / "strides.csv"
    path.write_text(mutate_text(base_stride_table(), steps), encoding="utf-8", errors="surrogateescape")
    return expect((str(path),), lambda: read_stride_table(path)), (str(path),)


CONFIG_CLASSES = ("gaitsam.estimators.smoother:SmootherConfig", "gaitsam.estimators.ekf_fs:EkfFsConfig")


def _config_class(index: int) -> type:
    import importlib

    module, name = CONFIG_CLASSES[index % len(CONFIG_CLASSES)].split(":")
    return getattr(importlib.import_module(module), name)


def _config(case: tuple[int, list, list, list[str]], folder: Path) -> tuple[Any, tuple[str, ...]]:
    import dataclasses

    from gaitsam.config import load_config, parse_assignments

    which, edits, raw, assignments = case
    cls = _config_class(which)
    fields = {
        f.name: f.default for f in dataclasses.fields(cls) if not isinstance(f.default, type(dataclasses.MISSING))
    }
    doc = {k: v for k, v in fields.items() if isinstance(v, bool | int | float | str)}
    path = folder / "config.toml"
    path.write_text(toml_text(mutate_toml(doc, edits, ("online", "unknown_field")), raw), errors="surrogateescape")
    names = (str(path), "--set")
    overrides = expect(names, lambda: parse_assignments(assignments))
    return expect(names, lambda: load_config(cls, path, overrides)), names


def _study(case: tuple[list, list], folder: Path) -> tuple[Any, tuple[str, ...]]:
    from gaitsam.study import load_study

    edits, raw = case
    doc = {
        "sessions": [str(base_session())],
        "study": {"name": "fuzz", "output": "out", "skip_s": 0.5, "metrics": ["joints", "strides"]},
        "sweep": {"presets": ["ideal"], "seeds": [1, 2], "duration": 5.0},
        "methods": [{"name": "ekf-fs", "label": "FS", "overrides": {"n_harmonics": 3}}, {"name": "batch"}],
    }
    path = folder / "study.toml"
    path.write_text(toml_text(mutate_toml(doc, edits, ("sweep", "study", "methods")), raw), errors="surrogateescape")
    return expect((str(path),), lambda: load_study(path)), (str(path),)


SESSION_CSV_FILES = ("imu_sacrum.csv", "imu_heel_r.csv", "markers.csv")
assignment = st.builds(
    lambda k, v: f"{k}={v}",
    st.sampled_from(
        [
            "imu.enabled",
            "use_imu",
            "n_harmonics",
            "batch.workers",
            "online.lag",
            "window_s",
            "nope",
            "marker.kernel",
            "q",
        ]
    ),
    st.sampled_from(NASTY) | st.text(max_size=12),
)

READERS: dict[str, Reader] = {
    "session_csv": Reader("session_csv", st.tuples(st.sampled_from(SESSION_CSV_FILES), mutations), _session_csv),
    "session_toml": Reader(
        "session_toml",
        st.tuples(st.sampled_from(("session.toml", "subject.toml")), toml_edits, st.lists(mutation, max_size=2)),
        _session_toml,
    ),
    "c3d": Reader(
        "c3d",
        st.tuples(
            # Flips mostly in the header and parameter section (the first three blocks), where ezc3d breaks.
            st.lists(
                st.tuples(st.integers(0, 1535) | st.integers(0, 1 << 20), st.integers(0, 255)), min_size=1, max_size=6
            ),
            st.none() | st.integers(0, 1 << 20),
        ),
        _c3d,
    ),
    "mot": Reader("mot", mutations, _mot),
    "trc": Reader("trc", mutations, _trc),
    "gdi_table": Reader("gdi_table", mutations, _stride_table),
    "config": Reader(
        "config",
        st.tuples(st.integers(0, 1), toml_edits, st.lists(mutation, max_size=2), st.lists(assignment, max_size=3)),
        _config,
    ),
    "study": Reader("study", st.tuples(toml_edits, st.lists(mutation, max_size=2)), _study),
}
"""Every reader the fuzz suite covers, by name."""
