"""The study TOML: which sessions, which methods with which configs, which metrics.

A study file::

    sessions = ["../data/sample/walk", "trials/s02"]   # session folders, relative to this file

    [study]
    name = "ekf-vs-smoother"
    output = "ekf-vs-smoother.out"   # relative to this file; `gaitsam compare --out` overrides
    skip_s = 0.5                     # seconds dropped before comparing with the truth
    metrics = ["joints", "strides", "gdi"]

    [sweep]                          # and/or a simulator sweep: subjects × seeds × presets
    presets = ["paper2021"]          # preset names (ideal, paper2021, hard) or simulator TOML files
    seeds = [1, 2, 3]
    subjects = ["default"]           # optional: subject TOML files (relative) or "default"
    duration = 10.0                  # s per simulated session
    motions = ["trials/walk01.c3d", { markers = "trials/walk02.trc", static = "trials/static02.trc" }]
                                     # optional: real marker trials drive the units instead of the
                                     # model (gaitsam.sim.from_markers); each lasts its trial's length
    distinct_subjects = true         # optional: seed k walks distinct real subject (k - 1) mod 6
                                     # (gaitsam.study.protocol.DISTINCT_SUBJECT_MOTIONS), so the
                                     # leave-one-subject-out GDI has subjects that differ

    [[methods]]
    name = "ekf-ca"                  # estimator registry name
    label = "EKF-CA"                 # column name in the tables (default: name); unique
    config = "configs/ekf-ca.toml"   # optional, relative to this file
    overrides = { update_form = "standard" }   # optional: config fields (as `--set`)

    [[methods]]
    name = "batch"

``sessions`` must be a top-level key (TOML puts keys after a table header inside
that table).  Every problem is a :class:`StudyError` naming the file, the field
and the fix.
"""

from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

METRICS = ("joints", "strides", "gdi")
"""Table I needs ``joints``; Table II ``strides`` and/or ``gdi``."""

_SAFE_NAME = re.compile(r"[^A-Za-z0-9._+-]+")


class StudyError(ValueError):
    """A study file that cannot be used; the message names the file, the field and the fix."""


def safe_name(text: str) -> str:
    """A folder-safe version of a session or method label."""
    name = _SAFE_NAME.sub("_", text).strip("._")
    return name or "unnamed"


@dataclass(frozen=True)
class MethodSpec:
    """One column of the comparison: an estimator with its config."""

    name: str
    label: str
    config: Path | None = None
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class MotionTrial:
    """A real marker trial that drives a sweep's sessions (with its static trial, if any)."""

    markers: str
    static: str | None = None


@dataclass(frozen=True)
class SweepSpec:
    """A simulator sweep: one session per (preset, subject, seed), or per (preset, motion, seed)."""

    presets: tuple[str, ...]
    seeds: tuple[int, ...]
    subjects: tuple[str, ...] = ("default",)
    duration: float = 10.0
    motions: tuple[MotionTrial, ...] = ()
    distinct_subjects: bool = False

    def session_names(self) -> list[tuple[str, str | MotionTrial, int, str]]:
        """(preset, subject or motion, seed, session name) of every simulated session, in sweep order."""
        out = []
        for preset in self.presets:
            for motion in self.motions:
                for seed in self.seeds:
                    out.append((preset, motion, seed, safe_name(f"{preset}_{Path(motion.markers).stem}_s{seed}")))
            for subject in () if self.motions else self.subjects:
                for seed in self.seeds:
                    subject_tag = "" if subject == "default" else f"_{safe_name(Path(subject).stem)}"
                    if self.distinct_subjects:
                        from gaitsam.study.protocol import distinct_subject_of_seed

                        subject_tag += f"_{distinct_subject_of_seed(seed)[0]}"
                    out.append((preset, subject, seed, safe_name(f"{preset}{subject_tag}_s{seed}")))
        return out


@dataclass
class StudySpec:
    """A parsed study file.

    Attributes
    ----------
    name : str
    path : Path or None
        The TOML file (None for a study built in code).
    output : Path
        Where sessions (of a sweep), results, the ledger and the tables go.
    sessions : list of Path
        Session folders.
    sweep : SweepSpec or None
    methods : list of MethodSpec
    metrics : tuple of str
    skip_s : float
    """

    name: str
    output: Path
    methods: list[MethodSpec]
    sessions: list[Path] = field(default_factory=list)
    sweep: SweepSpec | None = None
    metrics: tuple[str, ...] = METRICS
    skip_s: float = 0.5
    path: Path | None = None


def unsafe_output(output: str | Path) -> str | None:
    """Why ``output`` can never be a study's output folder (None when it can).

    The root folder, a home folder (or a folder holding home folders) are refused:
    a study writes ``results/``, ``ledger/`` and ``tables/`` there and ``--fresh``
    removes its own results from them.
    """
    folder = Path(os.path.abspath(Path(output).expanduser()))
    home = Path(os.path.abspath(Path.home()))
    if folder == Path(folder.anchor):
        return f"output = {str(output)!r} is the root folder"
    if home == folder or home.is_relative_to(folder):
        return f"output = {str(output)!r} is the home folder {home} or holds it"
    if folder.parent in (Path("/home"), Path("/Users"), Path("/root")) or folder == Path("/root"):
        return f"output = {str(output)!r} is a home folder"
    return None


def _nul_field(value: Any, where: str = "") -> str | None:
    """The dotted name of the first string (key or value) holding a NUL character, if any."""
    if isinstance(value, str):
        return where or "a value" if "\x00" in value else None
    if isinstance(value, dict):
        for key, item in value.items():
            name = f"{where}.{key}" if where else str(key)
            if "\x00" in str(key):
                return name
            found = _nul_field(item, name)
            if found is not None:
                return found
    if isinstance(value, list):
        for i, item in enumerate(value):
            found = _nul_field(item, f"{where}[{i}]")
            if found is not None:
                return found
    return None


def _fail(path: Path, message: str) -> StudyError:
    return StudyError(f"{path}: {message}")


def load_study(path: str | Path, *, output: str | Path | None = None) -> StudySpec:
    """Read and validate a study TOML (see the module docstring for the format)."""
    from gaitsam.io.files import InputFileError, read_text

    path = Path(path)
    try:
        doc = tomllib.loads(read_text(path, what="study file"))
    except FileNotFoundError:
        raise StudyError(f"{path}: study file not found") from None
    except InputFileError as e:
        raise StudyError(str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{path}: not valid TOML ({e})") from None
    nul = _nul_field(doc)
    if nul is not None:  # TOML allows \u0000, no path or name does
        raise _fail(path, f"{nul} holds a NUL character (\\u0000); remove it")
    base = path.resolve().parent
    known = {"study", "sessions", "sweep", "methods"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise _fail(path, f"unknown top-level key(s) {unknown}; a study has {sorted(known)}")

    study = doc.get("study", {})
    if not isinstance(study, dict):
        raise _fail(path, "[study] must be a table")
    for key in study:
        if key not in ("name", "output", "skip_s", "metrics", "description"):
            hint = " (put `sessions = [...]` before the first [table])" if key == "sessions" else ""
            raise _fail(path, f"[study] {key}: unknown field{hint}; known: name, output, skip_s, metrics, description")
    name = str(study.get("name", path.stem))
    raw_output = study.get("output", f"{path.stem}.out")
    if output is None and (not isinstance(raw_output, str) or not raw_output.strip()):
        raise _fail(path, f"[study] output = {raw_output!r}: give a folder name, e.g. output = '{path.stem}.out'")
    out = Path(output) if output is not None else base / raw_output
    unsafe = unsafe_output(out)
    if unsafe is not None:
        where = "--out" if output is not None else "[study]"
        raise _fail(path, f"{where} {unsafe}; give a folder of its own, e.g. output = '{path.stem}.out'")
    skip_s = study.get("skip_s", 0.5)
    if not isinstance(skip_s, int | float) or skip_s < 0:
        raise _fail(path, f"[study] skip_s = {skip_s!r}: give seconds ≥ 0")
    metrics = study.get("metrics", list(METRICS))
    if not isinstance(metrics, list) or not metrics or any(m not in METRICS for m in metrics):
        raise _fail(path, f"[study] metrics = {metrics!r}: choose from {list(METRICS)}")

    sessions_raw = doc.get("sessions", [])
    if not isinstance(sessions_raw, list) or any(not isinstance(s, str) for s in sessions_raw):
        raise _fail(path, "sessions must be a list of session folder paths, e.g. sessions = ['trials/s01']")
    sessions = []
    for i, s in enumerate(sessions_raw):
        folder = (base / s).resolve() if not Path(s).is_absolute() else Path(s)
        if not (folder / "session.toml").is_file():
            raise _fail(path, f"sessions[{i}] = {s!r}: {folder} is not a session folder (no session.toml)")
        sessions.append(folder)
    names = [f.name for f in sessions]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _fail(path, f"sessions: several folders are named {dup}; session folder names must be unique")

    sweep = None
    if "sweep" in doc:
        sweep = _parse_sweep(path, base, doc["sweep"])
    if not sessions and sweep is None:
        raise _fail(path, "no sessions: give sessions = [...] or a [sweep] table")

    methods_raw = doc.get("methods")
    if not isinstance(methods_raw, list) or not methods_raw:
        raise _fail(path, "no methods: add at least one [[methods]] table with name = '<estimator>'")
    methods = [_parse_method(path, base, i, m) for i, m in enumerate(methods_raw)]
    labels = [m.label for m in methods]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise _fail(path, f"[[methods]]: labels {dup} are used twice; give each entry a distinct label")
    return StudySpec(
        name=name,
        output=out,
        methods=methods,
        sessions=sessions,
        sweep=sweep,
        metrics=tuple(metrics),
        skip_s=float(skip_s),
        path=path,
    )


_SWEEP_KEYS = ("presets", "seeds", "subjects", "duration", "motions", "distinct_subjects")


def _parse_sweep(path: Path, base: Path, sweep: Any) -> SweepSpec:
    if not isinstance(sweep, dict):
        raise _fail(path, "[sweep] must be a table")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise _fail(path, f"[sweep] {key}: unknown field; known: {', '.join(_SWEEP_KEYS)}")
    presets = sweep.get("presets")
    if not isinstance(presets, list) or not presets or any(not isinstance(p, str) for p in presets):
        raise _fail(path, "[sweep] presets must be a non-empty list of simulator preset names")
    from gaitsam.sim.config import PRESETS

    for p in presets:
        # Checked here, not when the first session is simulated (after the output folder exists).
        if p not in PRESETS and not Path(p).is_file():
            raise _fail(
                path,
                f"[sweep] presets: {p!r} is neither a simulator preset ({', '.join(PRESETS)}) nor a simulator TOML "
                "file (a path from the folder gaitsam compare runs in)",
            )
    seeds = sweep.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or any(not isinstance(s, int) for s in seeds):
        raise _fail(path, f"[sweep] seeds = {seeds!r}: give a list of integers, e.g. seeds = [1, 2, 3]")
    subjects = sweep.get("subjects", ["default"])
    if not isinstance(subjects, list) or not subjects or any(not isinstance(s, str) for s in subjects):
        raise _fail(path, "[sweep] subjects must be a list of subject TOML paths or 'default'")
    resolved = []
    for i, s in enumerate(subjects):
        if s == "default":
            resolved.append(s)
            continue
        p = (base / s).resolve()
        if not p.is_file():
            raise _fail(path, f"[sweep] subjects[{i}] = {s!r}: {p} not found; give a subject TOML or 'default'")
        resolved.append(str(p))
    if any(s != "default" for s in resolved):
        import inspect

        from gaitsam.sim.simulate import simulate_session

        if "subject" not in inspect.signature(simulate_session).parameters:
            raise _fail(
                path,
                "[sweep] subjects: this version's simulator draws each subject from the preset's anthropometry "
                "(one per seed); use subjects = ['default'] and vary seeds or presets",
            )
    duration = sweep.get("duration", 10.0)
    if not isinstance(duration, int | float) or duration <= 0:
        raise _fail(path, f"[sweep] duration = {duration!r}: give seconds > 0")
    motions = _parse_motions(path, base, sweep.get("motions", []))
    if motions and any(s != "default" for s in resolved):
        raise _fail(path, "[sweep] motions: a marker trial gives its own subject; use subjects = ['default']")
    distinct = sweep.get("distinct_subjects", False)
    if not isinstance(distinct, bool):
        raise _fail(path, f"[sweep] distinct_subjects = {distinct!r}: give true or false")
    if distinct and motions:
        raise _fail(path, "[sweep] distinct_subjects: marker trials give their own motion; drop one of the two")
    return SweepSpec(tuple(presets), tuple(seeds), tuple(resolved), float(duration), motions, distinct)


def _parse_motions(path: Path, base: Path, motions: Any) -> tuple[MotionTrial, ...]:
    """``[sweep] motions``: marker trials (a path, or a table with ``markers`` and ``static``)."""
    if not isinstance(motions, list):
        raise _fail(path, "[sweep] motions must be a list of marker trials (C3D or TRC paths)")
    out = []
    for i, m in enumerate(motions):
        entry = {"markers": m} if isinstance(m, str) else m
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("markers"), str)
            or set(entry) - {"markers", "static"}
        ):
            raise _fail(path, f"[sweep] motions[{i}]: give a path or {{ markers = 'walk.c3d', static = 'static.c3d' }}")
        files = {}
        for key in ("markers", "static"):
            if key in entry:
                file = (base / str(entry[key])).resolve()
                if not file.is_file() or file.suffix.lower() not in (".c3d", ".trc"):
                    raise _fail(path, f"[sweep] motions[{i}].{key} = {entry[key]!r}: {file} is not a C3D or TRC file")
                files[key] = str(file)
        out.append(MotionTrial(files["markers"], files.get("static")))
    stems = [Path(m.markers).stem for m in out]
    dup = sorted({x for x in stems if stems.count(x) > 1})
    if dup:
        raise _fail(path, f"[sweep] motions: several trials are named {dup}; session names need distinct file names")
    return tuple(out)


def _parse_method(path: Path, base: Path, i: int, m: Any) -> MethodSpec:
    where = f"[[methods]] #{i + 1}"
    if not isinstance(m, dict) or "name" not in m:
        raise _fail(path, f"{where}: needs name = '<estimator>' (e.g. 'ekf-ca', 'batch')")
    for key in m:
        if key not in ("name", "label", "config", "overrides"):
            raise _fail(path, f"{where}: unknown field {key!r}; known: name, label, config, overrides")
    from gaitsam.estimators.registry import ESTIMATORS

    name = str(m["name"])
    if name not in ESTIMATORS:
        raise _fail(path, f"{where}: name = {name!r} is not an estimator; choose one of {sorted(ESTIMATORS)}")
    config = None
    if "config" in m:
        config = (base / str(m["config"])).resolve()
        if not config.is_file():
            raise _fail(path, f"{where}: config = {m['config']!r}: {config} not found")
    overrides = m.get("overrides", {})
    if not isinstance(overrides, dict):
        raise _fail(path, f"{where}: overrides must be a table, e.g. overrides = {{ n_harmonics = 4 }}")
    # Typed now, by the estimator's config fields, so that a bad value stops the study before it starts
    # and the input keys and provenance hold the values the estimator uses.
    from gaitsam.config import ConfigError
    from gaitsam.estimators.registry import make_config, method_overrides

    try:
        overrides = method_overrides(name, overrides, source=f"{path}: {where} overrides")
        make_config(name, config, overrides)
    except ConfigError as e:
        message = str(e)
        raise StudyError(message if message.startswith(str(path)) else f"{path}: {where}: {message}") from None
    label = str(m.get("label", name))
    if safe_name(label) != label:
        raise _fail(path, f"{where}: label {label!r} must use only letters, digits and . _ + -")
    return MethodSpec(name=name, label=label, config=config, overrides=dict(overrides))
