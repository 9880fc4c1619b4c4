"""One results folder per (session, method): what `gaitsam run`, studies and the demo write.

A results folder::

    <out>/
      coordinates.mot     the estimate, OpenSim .mot (inDegrees=yes, OpenSim signs)
      trajectory.npz      the Trajectory (q, q̇, q̈, covariance, array diagnostics), lossless
      diagnostics.json    scalar diagnostics, timings, online latency statistics, gait-analysis notes
      metrics.json        only when the session has a truth: per-DoF RMSD/CC (cm, deg), Table I rows,
                          stride-length errors and GDI of the truth
      events.json         heel strikes and toe-offs per side (Zeni et al. 2008) from FK of the estimate
      strides.csv         one row per stride (when gaitsam.gait.strides is installed)
      gdi.json            GDI / GPS per side (when gaitsam.gait.gdi / gps are installed)
      provenance.json     config, package versions, git revision, SHA-256 of every input file
      FLAGGED             only when the estimate failed the output checks (gaitsam.checks): the reasons
      COMPLETE            the manifest: SHA-256 of every file above and the input key; written last

The folder is built aside with :func:`gaitsam.io.atomic.atomic_directory` and renamed
into place, so an interrupted run leaves either the previous complete folder or
nothing; :func:`verify_results` re-checks the manifest, so a folder whose files were
altered or truncated afterwards does not count as done either.

The *input key* is the SHA-256 of the session files' checksums, the method name,
the config file's content and the overrides: a study skips a pair whose folder is
complete with the same input key, and reruns it when any input changed.

This module is the folder's format only (write, verify, read): what goes in is
computed by :mod:`gaitsam.pipeline` (the estimate) and :mod:`gaitsam.gait.trial` (gait
analysis, comparison with the truth); :mod:`gaitsam.report` reads it back.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import importlib
import importlib.metadata
import json
import platform
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam import __version__
from gaitsam.config import to_plain
from gaitsam.io.atomic import (
    atomic_directory,
    atomic_write_text,
    check_replaceable,
    folder_files,
    listed_in_manifest,
)
from gaitsam.io.files import file_sha256
from gaitsam.io.opensim import write_coordinates
from gaitsam.session import session_input_checksums
from gaitsam.trajectory import Trajectory

COORDINATES_FILE = "coordinates.mot"
TRAJECTORY_FILE = "trajectory.npz"
DIAGNOSTICS_FILE = "diagnostics.json"
METRICS_FILE = "metrics.json"
EVENTS_FILE = "events.json"
STRIDES_FILE = "strides.csv"
GDI_FILE = "gdi.json"
PROVENANCE_FILE = "provenance.json"
MANIFEST_FILE = "COMPLETE"
FLAGGED_FILE = "FLAGGED"
"""Present (and listed in the manifest, which repeats its reasons) when the estimate failed the
output checks of :mod:`gaitsam.checks`: the folder is written and intact, but not certified."""

DEFAULT_SKIP_S = 0.5
"""Seconds dropped at the start of a trial before comparing with the truth (filter convergence)."""

PROVENANCE_PACKAGES: tuple[str, ...] = (
    "gaitsam",
    "numpy",
    "scipy",
    "gtsam",
    "pin",
    "opencv-python-headless",
    "matplotlib",
    "dask",
    "distributed",
)


class ResultsError(ValueError):
    """A results folder that is missing, incomplete or altered; the message says which file."""


class EstimationError(RuntimeError):
    """An estimator that failed on a session (a solver's error, a numerical failure); names both."""


def estimation_failed(session_folder: str | Path, method: str, error: BaseException) -> EstimationError:
    """The error to raise when ``method`` fails on ``session_folder`` (the cause is chained)."""
    message = " ".join(str(error).split()) or type(error).__name__
    return EstimationError(
        f"{session_folder}: {method} could not estimate this session ({type(error).__name__}: {message}); "
        f"check it with `gaitsam info {session_folder}`, try another --method, or rerun with --debug and report it"
    )


REPLACEABLE_RESULTS = listed_in_manifest(MANIFEST_FILE)
"""An existing ``--out`` is replaced only when every file in it is listed in its manifest."""


def check_results_destination(out: str | Path) -> Path:
    """Refuse ``out`` before any work unless it is absent, empty or a gaitsam results folder."""
    return check_replaceable(out, replaceable=REPLACEABLE_RESULTS)


# =========================================================================== checksums
def folder_checksums(folder: str | Path, *, hidden: bool = False) -> dict[str, str]:
    """SHA-256 of every regular file under ``folder`` (relative POSIX path → digest), sorted.

    Hidden files and folders (a leftover ``.x.partial`` of an interrupted save) are
    skipped unless ``hidden``; a results folder's manifest covers them all, so that a
    dot-file slipped into it makes it incomplete.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ResultsError(f"{folder}: not a folder")
    if hidden:
        return {rel: file_sha256(folder / rel) for rel in folder_files(folder) if (folder / rel).is_file()}
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if path.is_file() and not any(part.startswith(".") for part in rel.parts):
            out[rel.as_posix()] = file_sha256(path)
    return out


def input_key(
    session_checksums: dict[str, str],
    method: str,
    *,
    config: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None,
    dependencies: dict[str, str] | None = None,
) -> str:
    """SHA-256 naming one (session, method, configuration) pair's inputs.

    The config file enters by its content, not its path, so moving a study folder
    does not invalidate its results; ``options`` holds run options that change the
    output (``skip_s``, online mode); ``dependencies`` the checksums of the other files
    the result depends on (:func:`dependency_checksums`).
    """
    doc = {
        "session": to_plain(session_checksums),
        "method": method,
        "config_sha256": file_sha256(config) if config is not None else None,
        "overrides": to_plain(overrides or {}),
        "options": to_plain(options or {}),
    }
    if dependencies:
        doc["dependencies"] = to_plain(dependencies)
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def dependency_checksums(method: str, config: str | Path | None = None, *, gait: bool = True) -> dict[str, str]:
    """SHA-256 of the files besides the session and the config file that a result depends on.

    The method's named preset (``batch-fast``, ``fg-ca``, ``fg-fs``) when no config
    file is given, and, with gait analysis, the GDI basis and the normative data.
    """
    out: dict[str, str] = {}
    if config is None:
        from gaitsam.estimators.registry import ESTIMATORS

        entry = ESTIMATORS.get(method)
        if entry is not None and entry.preset is not None:
            from importlib import resources

            preset = resources.files("gaitsam") / "configs" / f"{entry.preset}.toml"
            with resources.as_file(preset) as path:
                out[f"preset/{entry.preset}.toml"] = file_sha256(path)
    if gait:
        from gaitsam.gait.gdi import DEFAULT_BASIS_PATH
        from gaitsam.gait.gps import DEFAULT_NORMATIVE_PATH

        for path in (DEFAULT_BASIS_PATH, DEFAULT_NORMATIVE_PATH):
            if Path(path).is_file():
                out[f"data/{Path(path).name}"] = file_sha256(path)
    return out


# =========================================================================== provenance
def package_versions(names: tuple[str, ...] = PROVENANCE_PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution (None when not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision(path: str | Path | None = None) -> str | None:
    """``git describe --always --dirty`` of the checkout holding gaitsam, or None outside git."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(where), "describe", "--always", "--dirty", "--abbrev=40"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def estimator_config_dict(estimator: Any) -> dict | None:
    """The estimator's config dataclass as plain JSON-able data, when it exposes one."""
    for attr in ("config", "cfg", "config_"):
        cfg = getattr(estimator, attr, None)
        if cfg is not None and dataclasses.is_dataclass(cfg):
            return to_plain(dataclasses.asdict(cfg))
    return None


# =========================================================================== writing
@dataclass
class RunOptions:
    """Options of one run that change its output (they enter the input key)."""

    skip_s: float = DEFAULT_SKIP_S
    online: bool = False
    gait: bool = True
    calibration_bands: bool = True  # the calibration's uncertainty added to the covariance

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def write_results(
    folder: str | Path,
    trajectory: Trajectory,
    *,
    method: str,
    session_name: str = "",
    session_folder: str | Path | None = None,
    config: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    estimator_config: dict | None = None,
    options: RunOptions | None = None,
    diagnostics: dict | None = None,
    gait: dict | None = None,
    metrics: dict | None = None,
    flagged: list[str] | None = None,
) -> Path:
    """Write one complete results folder atomically and return its path.

    Parameters
    ----------
    folder : path
        The results folder (replaced as a whole when it exists).
    trajectory : Trajectory
        The estimate.
    method : str
        Registry name of the estimator.
    session_name : str
    session_folder : path, optional
        Where the session was read from; its files' SHA-256 go into the provenance
        and the input key.
    config, overrides, estimator_config :
        The config file, overrides and the resolved config dataclass (as a dict).
    options : RunOptions
    diagnostics : dict
        Run-level diagnostics (wall time, online latency statistics) added to the
        trajectory's own scalar diagnostics.
    gait : dict, optional
        :func:`gaitsam.gait.trial.analyse_gait` of the trajectory (events, strides,
        GDI and notes); None when gait analysis was off.
    metrics : dict, optional
        The comparison with the session's truth (``metrics.json``), when it has one.
    flagged : list of str, optional
        Why the estimate failed the output checks (:func:`gaitsam.checks.check_outputs`):
        the folder is then written with a ``FLAGGED`` file and not certified.
    """
    folder = Path(folder)
    options = options or RunOptions()
    checksums = session_input_checksums(session_folder) if session_folder is not None else {}
    dependencies = dependency_checksums(method, config, gait=options.gait)
    key = input_key(
        checksums, method, config=config, overrides=overrides, options=options.as_dict(), dependencies=dependencies
    )
    gait = gait or {"events": None, "strides": None, "gdi": None, "notes": ["gait analysis switched off"]}

    diag = {k: v for k, v in trajectory.diagnostics.items() if not isinstance(v, np.ndarray)}
    diag["arrays"] = {k: list(np.shape(v)) for k, v in trajectory.diagnostics.items() if isinstance(v, np.ndarray)}
    diag["n_samples"] = len(trajectory)
    diag["t_start"] = float(trajectory.t[0]) if len(trajectory) else None
    diag["t_end"] = float(trajectory.t[-1]) if len(trajectory) else None
    diag["has_covariance"] = trajectory.q_cov is not None
    diag["gait_notes"] = gait["notes"]
    diag.update(diagnostics or {})
    flagged = list(flagged or [])

    provenance = {
        "gaitsam_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "command": sys.argv,
        "method": method,
        "config_file": str(config) if config is not None else None,
        "config_file_text": Path(config).read_text(encoding="utf-8") if config is not None else None,
        "overrides": to_plain(overrides or {}),
        "config": estimator_config,
        "options": options.as_dict(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
        "git_revision": git_revision(),
        "inputs": {
            "session_folder": str(Path(session_folder).resolve()) if session_folder is not None else None,
            "session_name": session_name,
            "files_sha256": checksums,
            "dependencies_sha256": dependencies,
        },
        "input_key": key,
    }

    with atomic_directory(folder, replaceable=REPLACEABLE_RESULTS) as tmp:
        write_coordinates(tmp / COORDINATES_FILE, trajectory.t, trajectory.q, name=f"gaitsam {method}")
        trajectory.save(tmp / TRAJECTORY_FILE)
        _write_json(tmp / DIAGNOSTICS_FILE, diag)
        if metrics is not None:
            _write_json(tmp / METRICS_FILE, metrics)
        if gait["events"] is not None:
            _write_json(tmp / EVENTS_FILE, gait["events"])
        if gait["strides"] is not None:
            _write_strides(tmp / STRIDES_FILE, gait["strides"])
        if gait["gdi"] is not None:
            _write_json(tmp / GDI_FILE, gait["gdi"])
        _write_json(tmp / PROVENANCE_FILE, provenance)
        if flagged:
            _write_json(tmp / FLAGGED_FILE, {"reasons": flagged})
        # The manifest last: a folder without it (or with a mismatching one) is not done.
        manifest = {"input_key": key, "method": method, "files": folder_checksums(tmp, hidden=True)}
        if flagged:
            manifest["flagged"] = flagged
        _write_json(tmp / MANIFEST_FILE, manifest)
    return folder


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def _write_json(path: Path, doc: Any) -> Path:
    # NaN is not JSON: write null so that any reader (a browser, jq) can parse it.
    text = json.dumps(_nan_to_none(doc), indent=2, default=_json_default, allow_nan=False)
    return atomic_write_text(path, text + "\n")


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _nan_to_none(obj.tolist())
    return obj


def _write_strides(path: Path, rows: list[dict]) -> Path:
    from gaitsam.gait.strides import Stride, strides_to_csv

    return atomic_write_text(path, strides_to_csv([Stride(**r) for r in rows]))


# =========================================================================== reading
def verify_results(folder: str | Path, *, expected_key: str | None = None, allow_flagged: bool = False) -> str | None:
    """Why ``folder`` is not a complete, intact, certified results folder, or None when it is.

    Checks the manifest exists, lists every file, that every checksum matches and,
    when ``expected_key`` is given, that the folder was produced from those inputs.
    A folder whose estimate failed the output checks (``FLAGGED``) is not certified:
    its reasons are returned, unless ``allow_flagged`` (intact is then enough).
    """
    folder = Path(folder)
    manifest_path = folder / MANIFEST_FILE
    if not manifest_path.is_file():
        return f"{folder}: no {MANIFEST_FILE} manifest (never finished)"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        files = dict(manifest["files"])
    except (ValueError, KeyError, TypeError) as e:
        return f"{manifest_path}: unreadable manifest ({e})"
    if expected_key is not None and manifest.get("input_key") != expected_key:
        return f"{folder}: produced from other inputs (input key differs); rerun"
    actual = folder_checksums(folder, hidden=True)
    actual.pop(MANIFEST_FILE, None)
    if set(actual) != set(files):
        return f"{folder}: files {sorted(set(actual) ^ set(files))} differ from the manifest"
    for name, digest in files.items():
        if actual[name] != digest:
            return f"{folder}/{name}: checksum differs from the manifest (file altered or truncated)"
    flagged = manifest.get("flagged") if isinstance(manifest, dict) else None
    if flagged and not allow_flagged:
        more = f" (and {len(flagged) - 1} more)" if len(flagged) > 1 else ""
        return f"{folder}: flagged, not certified: {flagged[0]}{more}; see its {FLAGGED_FILE}"
    return None


def flag_reasons(folder: str | Path) -> list[str]:
    """Why the results folder's estimate is flagged (its manifest's ``flagged``), empty when it is not."""
    try:
        manifest = json.loads((Path(folder) / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    flagged = manifest.get("flagged") if isinstance(manifest, dict) else None
    return [str(r) for r in flagged] if isinstance(flagged, list) else []


@dataclass
class RunResults:
    """A results folder read back (after its manifest was verified).

    Attributes
    ----------
    folder : Path
    trajectory : Trajectory
    diagnostics, provenance : dict
    metrics : dict or None
        Present when the session had a truth.
    events, gdi : dict or None
    strides : list of dict or None
    """

    folder: Path
    trajectory: Trajectory
    diagnostics: dict
    provenance: dict
    metrics: dict | None = None
    events: dict | None = None
    strides: list[dict] | None = None
    gdi: dict | None = None
    manifest: dict = field(default_factory=dict)

    @property
    def method(self) -> str:
        return str(self.provenance.get("method", self.trajectory.method))

    @property
    def flagged(self) -> list[str]:
        """Why the estimate failed the output checks (empty when it is certified)."""
        return list(self.manifest.get("flagged") or [])

    @classmethod
    def load(cls, folder: str | Path, *, verify: bool = True) -> RunResults:
        """Read a results folder; ``verify`` checks it is complete and intact (a flagged one loads)."""
        folder = Path(folder)
        if verify:
            problem = verify_results(folder, allow_flagged=True)
            if problem is not None:
                raise ResultsError(problem)

        def read(name: str) -> Any:
            path = folder / name
            return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None

        strides = None
        if (folder / STRIDES_FILE).is_file():
            from gaitsam.io.tables import read_csv

            table = read_csv(folder / STRIDES_FILE)
            strides = [dict(zip(table.header, row)) for row in table.rows]
            for row in strides:
                for k, v in row.items():
                    try:
                        row[k] = int(v) if k == "index" else float(v)
                    except ValueError:
                        pass
        return cls(
            folder=folder,
            trajectory=Trajectory.load(folder / TRAJECTORY_FILE),
            diagnostics=read(DIAGNOSTICS_FILE) or {},
            provenance=read(PROVENANCE_FILE) or {},
            metrics=read(METRICS_FILE),
            events=read(EVENTS_FILE),
            strides=strides,
            gdi=read(GDI_FILE),
            manifest=read(MANIFEST_FILE) or {},
        )


# =========================================================================== one pair
def pair_input_key(
    session_folder: str | Path,
    method: str,
    *,
    config: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    options: RunOptions | None = None,
) -> str:
    """The input key :func:`gaitsam.pipeline.run_session` would record, computed without running."""
    options = options or RunOptions()
    return input_key(
        session_input_checksums(session_folder),
        method,
        config=config,
        overrides=overrides,
        options=options.as_dict(),
        dependencies=dependency_checksums(method, config, gait=options.gait),
    )


__all__ = [
    "FLAGGED_FILE",
    "MANIFEST_FILE",
    "EstimationError",
    "ResultsError",
    "RunOptions",
    "RunResults",
    "check_results_destination",
    "dependency_checksums",
    "file_sha256",
    "flag_reasons",
    "folder_checksums",
    "input_key",
    "pair_input_key",
    "verify_results",
    "write_results",
]
