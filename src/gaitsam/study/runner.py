"""Run every (session, method) pair of a study on Dask distributed, resumably.

Layout of a study's output folder::

    <output>/
      sessions/<name>/            simulated sessions of a [sweep] (saved atomically)
      results/<session>/<label>/  one results folder per pair (gaitsam.results), COMPLETE last
      results/<session>/<label>.error.json   a failed pair: its error and traceback
      ledger/<session>__<label>.jsonl        every attempt of the pair: start, done or failed
      tables/                     Tables I–III as CSV, Markdown and LaTeX (gaitsam.study.tables)

Ownership: the output folder is marked by ``gaitsam-study.json`` when the study
first writes to it, and an existing folder that is neither empty nor a study output
is refused; one writer at a time holds its lock (:func:`study_output`).  ``--fresh``
removes only the results folders and error files the ledger records, and only when
every file in such a folder is listed in its manifest.

Resuming: a pair is skipped when its results folder is complete, its manifest
checksums verify and its input key (session files, method, config content,
overrides, options) is the one this run would produce; any other pair runs.
Stopping: at most as many pairs are in flight as the cluster has worker threads,
so when the run is stopped (Ctrl-C, or the ``on_pair_done`` hook raising) no new
pair is submitted, the running ones finish and are recorded, and the exception
propagates.  A process killed outright leaves only hidden ``.partial`` folders,
which are not complete and rerun next time.
"""

from __future__ import annotations

import datetime as _dt
import inspect
import json
import os
import socket
import time
import traceback
from collections.abc import Callable
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from gaitsam.io.atomic import atomic_write_text, folder_files, output_lock
from gaitsam.study.spec import MotionTrial, StudyError, StudySpec, SweepSpec, safe_name, unsafe_output

STUDY_MARKER = "gaitsam-study.json"
"""Written in a study's output folder when the study first writes there: the folder is gaitsam's."""
LEGACY_STUDY_ENTRIES = frozenset({"sessions", "results", "ledger", "tables", "report.html", "report_figures"})
"""What an output folder of a study written before the marker existed may hold."""


@dataclass(frozen=True)
class Pair:
    """One (session, method) pair of a study, as plain data sent to a worker."""

    session: str
    session_folder: str
    label: str
    method: str
    config: str | None
    overrides: dict
    options: dict
    out: str
    ledger: str
    error_file: str

    @property
    def key(self) -> str:
        return f"{self.session}/{self.label}"


@dataclass
class StudyOutcome:
    """What one :func:`run_study` call did.

    Attributes
    ----------
    pairs : list of Pair
        Every pair of the study.
    skipped, done, failed : list of str
        Pair keys (``session/label``) skipped as already complete, run now, failed now.
    errors : dict
        Pair key → error message of the failed pairs.
    flagged : dict
        Pair key → why its estimate failed the output checks (:mod:`gaitsam.checks`), for
        pairs run now or skipped: written, but not certified.
    tables : dict
        Table name → written files (empty when the tables were not written).
    """

    pairs: list[Pair]
    skipped: list[str] = field(default_factory=list)
    done: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    errors: dict[str, str] = field(default_factory=dict)
    flagged: dict[str, list[str]] = field(default_factory=dict)
    tables: dict[str, list[Path]] = field(default_factory=dict)
    wall_time_s: float = 0.0


# =========================================================================== sessions
def simulate_sweep_session(sweep: SweepSpec, preset: str, subject: str | MotionTrial, seed: int, folder: str) -> str:
    """Simulate one sweep session into ``folder`` (atomically) unless it is already there.

    ``subject`` is a subject TOML or ``"default"`` (model-driven motion), or a real marker
    trial that drives the units (:mod:`gaitsam.sim.from_markers`).
    """
    from gaitsam.session import Session, SessionError

    path = Path(folder)
    if (path / "session.toml").is_file():
        with suppress(SessionError):
            Session.load(path)
            return folder
    from gaitsam import sim

    if isinstance(subject, MotionTrial):
        from gaitsam.sim.from_markers import simulate_from_markers

        session = simulate_from_markers(subject.markers, preset, seed=seed, static=subject.static)
        session.metadata["name"] = path.name
        session.save(path)
        return folder
    kwargs: dict[str, Any] = {"duration": sweep.duration, "seed": seed}
    if subject != "default":
        if "subject" not in inspect.signature(sim.simulate_session).parameters:
            raise StudyError("[sweep] subjects: this simulator has no subject option; use subjects = ['default']")
        from gaitsam.subject import Subject

        kwargs["subject"] = Subject.load(subject)
    config: Any = preset
    if sweep.distinct_subjects:
        from gaitsam.study.protocol import distinct_subject_config, distinct_subject_of_seed

        config = distinct_subject_config(sim.load_preset(preset), seed)
    session = sim.simulate_session(config, **kwargs)
    session.metadata["name"] = path.name
    if sweep.distinct_subjects:
        # Seeds that walk the same real subject are one subject of the protocol.
        session.metadata["participant"] = distinct_subject_of_seed(seed)[0]
    session.save(path)
    return folder


def plan_sessions(spec: StudySpec) -> list[tuple[str, Path, tuple | None]]:
    """(name, folder, sweep entry or None) of every session of the study."""
    out: list[tuple[str, Path, tuple | None]] = [(f.name, f, None) for f in spec.sessions]
    if spec.sweep is not None:
        for preset, subject, seed, name in spec.sweep.session_names():
            out.append((name, spec.output / "sessions" / name, (preset, subject, seed)))
    names = [n for n, _, _ in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise StudyError(f"{spec.path}: session names {dup} occur twice (listed and simulated); rename one")
    return out


def plan_pairs(spec: StudySpec, sessions: list[tuple[str, Path, tuple | None]]) -> list[Pair]:
    """Every (session, method) pair, sessions outer, methods inner."""
    from gaitsam.results import RunOptions

    options = asdict(RunOptions(skip_s=spec.skip_s, gait=bool({"strides", "gdi"} & set(spec.metrics))))
    pairs = []
    for name, folder, _ in sessions:
        for m in spec.methods:
            out = spec.output / "results" / name / m.label
            pairs.append(
                Pair(
                    session=name,
                    session_folder=str(folder),
                    label=m.label,
                    method=m.name,
                    config=str(m.config) if m.config is not None else None,
                    overrides=dict(m.overrides),
                    options=options,
                    out=str(out),
                    ledger=str(spec.output / "ledger" / f"{safe_name(name)}__{m.label}.jsonl"),
                    error_file=str(out.with_name(f"{m.label}.error.json")),
                )
            )
    return pairs


# =========================================================================== the output folder
def study_output_problem(output: str | Path) -> str | None:
    """Why ``output`` may not receive a study's files (None: it is absent, empty or a study output)."""
    folder = Path(output)
    unsafe = unsafe_output(folder)
    if unsafe is not None:
        return unsafe
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        return f"{folder}: exists and is not a folder"
    if not folder.exists() or (folder / STUDY_MARKER).is_file():
        return None
    entries = {p.name for p in folder.iterdir()}
    if not entries:
        return None
    if "ledger" in entries and entries <= LEGACY_STUDY_ENTRIES and _only_ledgers(folder / "ledger"):
        return None  # written by a gaitsam of before the marker
    return f"{folder}: exists and is not a gaitsam study output (no {STUDY_MARKER})"


def _only_ledgers(folder: Path) -> bool:
    return folder.is_dir() and all(name.endswith(".jsonl") for name in folder_files(folder))


@contextmanager
def study_output(spec: StudySpec, *, fresh: bool = False, progress: Callable[[str], None] | None = None):
    """Hold the study output's writer lock, refuse a folder that is not a study output, mark it.

    With ``fresh``, the results the ledger records are removed first
    (:func:`remove_recorded_results`).  Re-entrant: :func:`run_study` holds it too.
    """
    problem = study_output_problem(spec.output)
    if problem is not None:
        raise StudyError(f"{problem}; choose another output folder ([study] output or --out)")
    with output_lock(spec.output, what="study output"):
        problem = study_output_problem(spec.output)
        if problem is not None:
            raise StudyError(f"{problem}; choose another output folder ([study] output or --out)")
        marker = spec.output / STUDY_MARKER
        if not marker.is_file():
            doc = {
                "study": spec.name,
                "study_file": str(spec.path) if spec.path is not None else None,
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            }
            atomic_write_text(marker, json.dumps(doc, indent=2) + "\n")
        if fresh:
            removed, kept = remove_recorded_results(spec.output)
            if progress is not None:
                progress(f"--fresh: removed {len(removed)} results folder(s) and error file(s) the ledger records")
                for note in kept:
                    progress(f"--fresh: kept {note}")
        yield spec.output


def remove_recorded_results(output: str | Path) -> tuple[list[Path], list[str]]:
    """Remove what the study's ledger says the study wrote; returns (removed, kept with why).

    A results folder is removed only when every file in it is listed in its manifest
    (otherwise someone added files: it is kept, and its pair will refuse to replace
    it); an error file only when it is the JSON a failed pair writes.  The ledger files
    are removed last.  Nothing the ledger does not name is touched.
    """
    import shutil

    from gaitsam.results import REPLACEABLE_RESULTS

    output = Path(output)
    ledger_folder = output / "ledger"
    removed: list[Path] = []
    kept: list[str] = []
    if not ledger_folder.is_dir():
        return removed, kept
    ledgers = sorted(p for p in ledger_folder.glob("*.jsonl") if p.is_file())
    for ledger in ledgers:
        outs, errors = set(), set()
        for entry in read_ledger(ledger):
            if not isinstance(entry, dict) or not isinstance(entry.get("pair"), str):
                continue
            out = entry.get("out") or f"results/{entry['pair']}"
            outs.add(_inside(output, out))
            error = entry.get("error_file") or f"results/{entry['pair']}.error.json"
            errors.add(_inside(output, error))
        for folder in sorted(p for p in outs if p is not None and p.is_dir()):
            reason = REPLACEABLE_RESULTS(folder)
            if reason is None:
                shutil.rmtree(folder)
                removed.append(folder)
            else:
                kept.append(reason)
        for file in sorted(p for p in errors if p is not None and p.is_file()):
            if _is_error_file(file):
                file.unlink()
                removed.append(file)
            else:
                kept.append(f"{file}: not a pair's error file")
        ledger.unlink()
    return removed, kept


def _inside(output: Path, relative: str) -> Path | None:
    """``output / relative`` when it stays inside ``output`` (a ledger cannot point elsewhere)."""
    path = Path(os.path.abspath(output / relative))
    return path if path.is_relative_to(Path(os.path.abspath(output))) else None


def _is_error_file(path: Path) -> bool:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and {"pair", "error"} <= set(doc)


# =========================================================================== one pair
def _ledger(pair: Pair, event: str, **extra: Any) -> None:
    path = Path(pair.ledger)
    path.parent.mkdir(parents=True, exist_ok=True)
    output = path.parent.parent
    entry = {
        "event": event,
        "pair": pair.key,
        # What this pair writes, relative to the study output: --fresh removes exactly these.
        "out": os.path.relpath(os.path.abspath(pair.out), os.path.abspath(output)),
        "error_file": os.path.relpath(os.path.abspath(pair.error_file), os.path.abspath(output)),
        "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        **extra,
    }
    # One pair has one writer at a time (the driver never submits a pair twice at once),
    # so an append of one line is enough; readers skip a torn last line.
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_ledger(path: str | Path) -> list[dict]:
    """The events of one pair's ledger (a torn last line from a kill is ignored)."""
    out = []
    path = Path(path)
    if not path.is_file():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        with suppress(ValueError):
            out.append(json.loads(line))
    return out


def run_pair(pair: Pair, _session_ready: Any = None) -> dict:
    """Run one pair on a worker: estimate, write its results folder, record the attempt.

    Never raises for a failing estimator: the error is returned and written to
    ``<label>.error.json`` so that one bad pair does not stop the study.
    """
    from gaitsam.pipeline import run_session
    from gaitsam.results import RunOptions

    _ledger(pair, "start")
    start = time.perf_counter()
    try:
        run_session(
            pair.session_folder,
            pair.method,
            pair.out,
            config=pair.config,
            overrides=pair.overrides,
            options=RunOptions(**pair.options),
        )
    except Exception as e:  # a failing pair is recorded, not fatal (issue 9)
        message = f"{type(e).__name__}: {e}"
        atomic_write_text(
            pair.error_file,
            json.dumps(
                {"pair": pair.key, "method": pair.method, "error": message, "traceback": traceback.format_exc()},
                indent=2,
            )
            + "\n",
        )
        _ledger(pair, "failed", error=message, wall_time_s=time.perf_counter() - start)
        return {"pair": pair.key, "status": "failed", "error": message}
    with suppress(FileNotFoundError):
        os.unlink(pair.error_file)
    wall = time.perf_counter() - start
    from gaitsam.results import flag_reasons

    flagged = flag_reasons(pair.out)
    _ledger(pair, "done", wall_time_s=wall, **({"flagged": flagged} if flagged else {}))
    result = {"pair": pair.key, "status": "flagged" if flagged else "done", "wall_time_s": wall}
    if flagged:
        result["flagged"] = flagged
    return result


def pair_is_complete(pair: Pair, session_checksums: dict[str, str] | None = None) -> bool:
    """True when the pair's results folder is complete, intact and from the same inputs.

    ``session_checksums`` (from :func:`gaitsam.session.session_input_checksums`) saves
    hashing the session's files again for every method of the session.
    """
    from gaitsam.results import dependency_checksums, input_key, verify_results
    from gaitsam.session import SessionError, session_input_checksums

    if not Path(pair.session_folder, "session.toml").is_file() or not Path(pair.out).is_dir():
        return False
    try:
        checksums = session_checksums if session_checksums is not None else session_input_checksums(pair.session_folder)
    except (SessionError, OSError):
        return False  # the pair runs, and its failure says what is wrong with the session
    dependencies = dependency_checksums(pair.method, pair.config, gait=bool(pair.options.get("gait", True)))
    key = input_key(
        checksums,
        pair.method,
        config=pair.config,
        overrides=pair.overrides,
        options=pair.options,
        dependencies=dependencies,
    )
    # A flagged pair is complete (rerunning it would give the same flags); the outcome lists it.
    return verify_results(pair.out, expected_key=key, allow_flagged=True) is None


# =========================================================================== the engine
def evaluate_on_cluster(
    function: Callable[[Any], Any],
    items: list[Any],
    *,
    client: Any = None,
    scheduler: str | None = None,
    n_workers: int | None = None,
    processes: bool = True,
) -> list[Any]:
    """``[function(item) for item in items]`` on the study engine, in item order.

    For batches of independent evaluations other than (session, method) pairs, such
    as the candidate configurations of an EKF-CA tuning (paper Eq. 9): the same
    ``LocalCluster`` or ``tcp://`` scheduler as :func:`run_study`.  ``function`` must
    be importable by the workers (a module-level function).
    """
    own = client is None
    if own:
        client = connect(scheduler, n_workers=n_workers, processes=processes)
    try:
        futures = client.map(function, items, pure=False)
        return client.gather(futures)
    finally:
        if own:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None:
                cluster.close()


def connect(scheduler: str | None = None, *, n_workers: int | None = None, processes: bool = True) -> Any:
    """A Dask ``Client``: to ``scheduler`` (``tcp://HOST:PORT``) or to a new ``LocalCluster``.

    The local cluster runs one single-threaded worker per core (each pair is
    single-threaded work: BLAS is pinned to one thread per worker, see
    docs/engineering-notes.md).
    """
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s")
        except OSError as e:
            raise StudyError(f"--scheduler {scheduler}: cannot connect ({e}); is `dask scheduler` running?") from None
    n = n_workers or max(1, os.cpu_count() or 1)
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    kwargs: dict[str, Any] = {"env": env} if processes else {}
    # ":0": a free port, so that several studies (or tests) can run side by side.
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=processes, dashboard_address=":0", **kwargs)
    return Client(cluster)


def run_study(
    spec: StudySpec,
    *,
    client: Any = None,
    scheduler: str | None = None,
    n_workers: int | None = None,
    processes: bool = True,
    on_pair_done: Callable[[dict, StudyOutcome], None] | None = None,
    write_tables: bool = True,
    progress: Callable[[str], None] | None = None,
    fresh: bool = False,
) -> StudyOutcome:
    """Run (or resume) a study and write its tables.

    Parameters
    ----------
    spec : StudySpec
    client : distributed.Client, optional
        An existing client; otherwise one is made with :func:`connect` and closed at the end.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of an existing Dask scheduler (dask-jobqueue, SLURM...).
    n_workers, processes :
        For the default ``LocalCluster``.
    on_pair_done : callable, optional
        Called in the driver with each finished pair's result and the outcome so far;
        if it raises, the study stops cleanly (running pairs finish, nothing new starts)
        and the exception propagates.  The CLI's progress display and the tests' kill
        switch use it.
    write_tables : bool
        Write Tables I–III over all complete pairs at the end.
    progress : callable, optional
        Receives one-line status messages.
    fresh : bool
        First remove the results the ledger records (:func:`remove_recorded_results`),
        so that every pair runs again.

    The output folder must be absent, empty or a study output; it is locked against
    a second writer for the whole run (:func:`study_output`).
    """
    say = progress or (lambda message: None)
    with study_output(spec, fresh=fresh, progress=say):
        return _run_study(
            spec,
            client=client,
            scheduler=scheduler,
            n_workers=n_workers,
            processes=processes,
            on_pair_done=on_pair_done,
            write_tables=write_tables,
            say=say,
        )


def _run_study(spec, *, client, scheduler, n_workers, processes, on_pair_done, write_tables, say) -> StudyOutcome:
    from distributed import as_completed

    start = time.perf_counter()
    sessions = plan_sessions(spec)
    pairs = plan_pairs(spec, sessions)
    outcome = StudyOutcome(pairs=pairs)
    own_client = client is None
    if own_client:
        client = connect(scheduler, n_workers=n_workers, processes=processes)
    try:
        # Simulated sessions first (each once, skipped when already saved).
        ready: dict[str, Any] = {}
        for name, folder, entry in sessions:
            if entry is not None and not (folder / "session.toml").is_file():
                preset, subject, seed = entry
                ready[name] = client.submit(
                    simulate_sweep_session, spec.sweep, preset, subject, seed, str(folder), key=f"simulate-{name}"
                )
        if ready:
            say(f"simulating {len(ready)} session(s)")
            for name, fut in ready.items():
                try:
                    fut.result()
                except Exception as e:
                    raise StudyError(f"simulating session {name} failed: {type(e).__name__}: {e}") from e

        from gaitsam.session import SessionError, session_input_checksums

        todo = []
        checksums: dict[str, dict[str, str]] = {}
        for pair in pairs:
            if pair.session_folder not in checksums and Path(pair.session_folder).is_dir():
                with suppress(SessionError, OSError):
                    checksums[pair.session_folder] = session_input_checksums(pair.session_folder)
            if pair_is_complete(pair, checksums.get(pair.session_folder)):
                outcome.skipped.append(pair.key)
                from gaitsam.results import flag_reasons

                if flag_reasons(pair.out):
                    outcome.flagged[pair.key] = flag_reasons(pair.out)
            else:
                todo.append(pair)
        say(f"{len(pairs)} pairs: {len(outcome.skipped)} already complete, {len(todo)} to run")

        slots = max(1, sum(client.nthreads().values()))
        queue = list(todo)
        running = as_completed()
        in_flight = 0

        def submit_next() -> None:
            nonlocal in_flight
            pair = queue.pop(0)
            running.add(client.submit(run_pair, pair, key=f"pair-{safe_name(pair.key)}-{time.time_ns()}", pure=False))
            in_flight += 1
            say(f"started: {pair.key}")

        while queue and in_flight < slots:
            submit_next()
        stop: BaseException | None = None
        while in_flight:
            try:
                future = next(running)
            except StopIteration:
                break
            except KeyboardInterrupt as e:  # Ctrl-C: let the running pairs finish; twice: abandon them
                if stop is not None:
                    raise
                stop = e
                queue.clear()
                say("stopping: waiting for the running pairs to finish (Ctrl-C again to abandon them)")
                continue
            in_flight -= 1
            try:
                result = future.result()
            except Exception as e:  # the worker itself died: record and go on
                result = {"pair": "?", "status": "failed", "error": f"{type(e).__name__}: {e}"}
            if result["status"] in ("done", "flagged"):
                outcome.done.append(result["pair"])
                if result.get("flagged"):
                    outcome.flagged[result["pair"]] = result["flagged"]
            else:
                outcome.failed.append(result["pair"])
                outcome.errors[result["pair"]] = result["error"]
            say(f"{result['status']}: {result['pair']}" + (f" ({result['error']})" if "error" in result else ""))
            if on_pair_done is not None and stop is None:
                try:
                    on_pair_done(result, outcome)
                except BaseException as e:
                    stop = e
                    queue.clear()
            if queue and stop is None:
                submit_next()
        if stop is not None:
            raise stop
    finally:
        if own_client:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None:
                cluster.close()
    if write_tables:
        from gaitsam.study.tables import write_study_tables

        outcome.tables = write_study_tables(spec, pairs)
    outcome.wall_time_s = time.perf_counter() - start
    return outcome
