"""A session folder on disk: its files, reading them with every check, writing them atomically.

The folder (documented field by field in ``docs/file-formats.md``) is described in
:mod:`gaitsam.session`.  :func:`load_session` reads and validates everything before
returning, and every problem is a :class:`SessionError` naming the file, the line and
the fix; :func:`write_session` writes a folder that :func:`load_session` reads back.
"""

from __future__ import annotations

import datetime as _dt
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import tomli_w

from gaitsam import __version__
from gaitsam.config import ConfigError, check_toml_value
from gaitsam.conventions import ACC_UNITS, GYRO_UNITS, UNIT_NAMES, pose_from_position_quat, pose_to_position_quat
from gaitsam.io.atomic import folder_files
from gaitsam.io.files import InputFileError, file_sha256, read_text, regular_file
from gaitsam.io.opensim import MotFileError, read_coordinates, write_coordinates
from gaitsam.io.tables import CsvTable, format_floats, format_ints, read_csv, write_csv
from gaitsam.session_checks import QUATERNION_NORM_TOLERANCE, check_imu, check_markers, check_unit_names
from gaitsam.streams import ImuStream, MarkerObservations
from gaitsam.subject import Subject, SubjectError

SESSION_FILE = "session.toml"
SUBJECT_FILE = "subject.toml"
MARKERS_FILE = "markers.csv"
TRUTH_COORDINATES_FILE = "truth/coordinates.mot"
TRUTH_SENSORS_FILE = "truth/sensors.npz"
TRUTH_SUBJECT_FILE = "truth/subject.toml"

IMU_COLUMNS: tuple[str, ...] = ("t", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")
"""Header of an ``imu_<unit>.csv`` (s, m/s², rad/s)."""

MARKER_COLUMNS: tuple[str, ...] = (
    "t",
    "frame",
    "camera",
    "unit",
    "role",
    "marker_id",
    "px",
    "py",
    "pz",
    "qw",
    "qx",
    "qy",
    "qz",
    "reproj_error",
    "alt_px",
    "alt_py",
    "alt_pz",
    "alt_qw",
    "alt_qx",
    "alt_qy",
    "alt_qz",
    "alt_reproj_error",
    "c0x",
    "c0y",
    "c1x",
    "c1y",
    "c2x",
    "c2y",
    "c3x",
    "c3y",
)
"""Header of ``markers.csv``: one row per (camera, marker, frame), poses in R0."""

_MARKER_REQUIRED_FLOATS = ("t", "px", "py", "pz", "qw", "qx", "qy", "qz")
_MARKER_OPTIONAL_FLOATS = tuple(c for c in MARKER_COLUMNS[13:])


class SessionError(ValueError):
    """A session that cannot be loaded or saved.

    ``problems`` lists every problem found, each naming the file, the line and
    the fix; the message is all of them, one per line.
    """

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


# ============================================================================ files
ALLOW_EXTERNAL_KEY = "allow_external_files"
"""``[session] allow_external_files = true`` lets session.toml name files outside the folder."""


def session_files(folder: str | Path) -> dict[str, Path]:
    """Every file the ``session.toml`` of ``folder`` makes gaitsam read, by role.

    Roles are ``session``, ``subject``, ``imu/<unit>``, ``markers`` and
    ``truth/coordinates``, ``truth/sensors``, ``truth/subject``.  A path that leaves the folder (``..``, an absolute path, a symlink pointing out) is a
    :class:`SessionError` unless ``[session] allow_external_files = true``.  Only
    session.toml is read: this is cheap enough for every resume check of a study.
    """
    folder = Path(folder)
    toml_path = folder / SESSION_FILE
    try:
        meta = tomllib.loads(read_text(toml_path, what="session file"))
    except tomllib.TOMLDecodeError as e:
        raise SessionError(f"{toml_path}: not valid TOML ({e}); fix the syntax at that line") from None
    problems: list[str] = []
    files = _session_paths(folder, meta, problems)
    if problems:
        raise SessionError(problems)
    return files


def _table(meta: dict, key: str, where: str, problems: list[str]) -> dict:
    value = meta.get(key, {})
    if not isinstance(value, dict):
        problems.append(f"{where}: [{key}] must be a table (a [{key}] header with key = value lines), got {value!r}")
        return {}
    return value


def _session_paths(folder: Path, meta: dict, problems: list[str]) -> dict[str, Path]:
    where = str(folder / SESSION_FILE)
    sess = _table(meta, "session", where, problems)
    allow = sess.get(ALLOW_EXTERNAL_KEY, False)
    if not isinstance(allow, bool):
        problems.append(f"{where}: [session] {ALLOW_EXTERNAL_KEY} = {allow!r}; write true or false")
        allow = False
    root = folder.resolve()

    def inside(name: object, field: str) -> Path | None:
        if not isinstance(name, str) or not name or "\x00" in name:
            problems.append(f"{where}: {field} = {name!r}; give a file name relative to the session folder")
            return None
        path = folder / name
        if not allow and not path.resolve().is_relative_to(root):
            problems.append(
                f"{where}: {field} = {name!r} points outside the session folder ({path.resolve()}); copy the file "
                f"into the session, or set [session] {ALLOW_EXTERNAL_KEY} = true to read it from there"
            )
            return None
        return path

    out: dict[str, Path] = {"session": folder / SESSION_FILE}
    candidates: list[tuple[str, object, str]] = [("subject", sess.get("subject", SUBJECT_FILE), "[session] subject")]
    units_table = _table(meta, "units", where, problems)
    streams = _table(meta, "streams", where, problems)
    names = units_table.get("names", [])
    units = [u for u in names if isinstance(u, str)] if isinstance(names, list) else []
    imu_files = streams.get("imu", {})
    imu_files = imu_files if isinstance(imu_files, dict) else {}
    for unit in units:
        candidates.append((f"imu/{unit}", imu_files.get(unit, f"imu_{unit}.csv"), f"[streams.imu] {unit}"))
    # A session without cameras (IMU only) has no markers.csv: accepted when session.toml
    # names none; a marker file it names must exist.
    if "markers" in streams or (folder / MARKERS_FILE).exists():
        candidates.append(("markers", streams.get("markers", MARKERS_FILE), "[streams] markers"))
    if "truth" in meta:
        truth = _table(meta, "truth", where, problems)
        candidates.append(
            ("truth/coordinates", truth.get("coordinates", TRUTH_COORDINATES_FILE), "[truth] coordinates")
        )
        for key in ("sensors", "subject"):
            if key in truth:
                candidates.append((f"truth/{key}", truth[key], f"[truth] {key}"))
    for role, name, field_name in candidates:
        path = inside(name, field_name)
        if path is not None:
            out[role] = path
    return out


def session_input_checksums(folder: str | Path) -> dict[str, str]:
    """SHA-256 of every file the session's results depend on: those its session.toml names.

    Keys are paths relative to the folder, or absolute for a file outside it
    (``[session] allow_external_files``), so that a change to any of them, inside or
    out, changes a result's input key; files the session does not read (videos,
    notes) do not count.  A listed file that is missing is left out (loading the
    session reports it).
    """
    folder = Path(folder)
    root = folder.resolve()
    out: dict[str, str] = {}
    for path in session_files(folder).values():
        real = path.resolve()
        if real.is_file():
            name = real.relative_to(root).as_posix() if real.is_relative_to(root) else str(real)
            out[name] = file_sha256(real)
    return dict(sorted(out.items()))


def replaceable_session(folder: Path) -> str | None:
    """Why the existing ``folder`` may not be replaced by a session save (None: it may).

    It may when every file in it is one its own ``session.toml`` lists: a session
    gaitsam wrote.  Anything else (videos, notes, another program's files) is kept.
    """
    try:
        listed = {path.resolve() for path in session_files(folder).values()}
    except (SessionError, FileNotFoundError, OSError) as e:
        return f"{folder}: exists and is not a gaitsam session ({str(e).splitlines()[0]})"
    root = folder.resolve()
    foreign = [rel for rel in folder_files(folder) if (root / rel).resolve() not in listed]
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        return f"{folder}: holds files that are not part of its session ({shown})"
    return None


# ============================================================================ reading
def _read_table(
    path: Path, columns: tuple[str, ...], problems: list[str], text: tuple[str, ...] = ()
) -> CsvTable | None:
    """The table at ``path`` with every column of ``columns`` (read as numbers unless in
    ``text``: a long session's streams cost the memory of their numbers), or None with
    the problems recorded."""
    try:
        table = read_csv(path, number_columns=[c for c in columns if c not in text])
    except FileNotFoundError:
        problems.append(f"{path}: file not found; it is listed (or expected) in {SESSION_FILE} [streams]")
        return None
    except InputFileError as e:
        problems.append(str(e))
        return None
    problems.extend(table.problems)
    if not table.header:
        return None
    missing = [c for c in columns if c not in table.header]
    if missing:
        problems.append(f"{path}: line 1: missing columns {missing}; the header must contain {','.join(columns)}")
        return None
    return table


def _read_imu(path: Path, problems: list[str]) -> tuple[ImuStream, np.ndarray] | None:
    table = _read_table(path, IMU_COLUMNS, problems)
    if table is None:
        return None
    local: list[str] = []
    cols = {c: table.float_column(c, required=False, problems=local) for c in IMU_COLUMNS}
    problems.extend(local)
    stream = ImuStream(
        t=cols["t"],
        acc=np.column_stack([cols["acc_x"], cols["acc_y"], cols["acc_z"]]),
        gyro=np.column_stack([cols["gyro_x"], cols["gyro_y"], cols["gyro_z"]]),
    )
    return stream, table.lines


def _read_markers(path: Path, problems: list[str]) -> tuple[MarkerObservations, np.ndarray] | None:
    table = _read_table(path, MARKER_COLUMNS, problems, text=("camera", "unit", "role"))
    if table is None:
        return None
    cols = {c: table.float_column(c, required=False, problems=problems) for c in _MARKER_REQUIRED_FLOATS}
    cols.update({c: table.float_column(c, required=False, problems=problems) for c in _MARKER_OPTIONAL_FLOATS})
    frame, marker_id = table.int_column("frame", problems), table.int_column("marker_id", problems)
    camera, unit, role = (table.text_column(c) for c in ("camera", "unit", "role"))
    lines = table.lines
    del table  # its columns are in cols: each is freed once stacked below (a long session's markers are large)

    def stack(*names: str) -> np.ndarray:
        return np.column_stack([cols.pop(c) for c in names])

    obs = MarkerObservations(
        t=cols.pop("t"),
        frame=frame,
        camera=camera,
        unit=unit,
        role=role,
        marker_id=marker_id,
        position=stack("px", "py", "pz"),
        quaternion=stack("qw", "qx", "qy", "qz"),
        reproj_error=cols.pop("reproj_error"),
        alt_position=stack("alt_px", "alt_py", "alt_pz"),
        alt_quaternion=stack("alt_qw", "alt_qx", "alt_qy", "alt_qz"),
        alt_reproj_error=cols.pop("alt_reproj_error"),
        corners=stack(*(f"c{k}{a}" for k in range(4) for a in "xy")).reshape(-1, 4, 2),
    )
    return obs, lines


def _pose_from_toml(value, where: str, problems: list[str], file: str = SESSION_FILE) -> np.ndarray | None:
    try:
        p = np.asarray(value["position"], dtype=float)
        q = np.asarray(value["quaternion"], dtype=float)
        if p.shape != (3,) or q.shape != (4,) or abs(np.linalg.norm(q) - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise ValueError
    except (KeyError, TypeError, ValueError):
        problems.append(
            f"{file}: {where} must be {{ position = [x, y, z], quaternion = [w, x, y, z] }} "
            "(m, unit quaternion) or omitted"
        )
        return None
    return pose_from_position_quat(p, q)


def load_session(folder: Path, session_type: type, truth_type: type):
    """Read and validate a session folder; every problem is raised at once.

    ``session_type`` and ``truth_type`` are :class:`~gaitsam.session.Session` and
    :class:`~gaitsam.session.SessionTruth` (passed in: this module sits below them).
    """
    toml_path = folder / SESSION_FILE
    if not folder.is_dir():
        raise SessionError(f"{folder}: not a folder; a session is a folder with {SESSION_FILE} in it")
    try:
        meta = tomllib.loads(read_text(toml_path, what="session file"))
    except FileNotFoundError:
        raise SessionError(f"{toml_path}: not found; a session folder starts with {SESSION_FILE}") from None
    except InputFileError as e:
        raise SessionError(str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise SessionError(f"{toml_path}: not valid TOML ({e}); fix the syntax at that line") from None

    problems: list[str] = []
    where = str(toml_path)
    # Every file comes from session.toml through one resolution, checked to stay in the folder.
    files = _session_paths(folder, meta, problems)
    sess = _table(meta, "session", where, problems)
    units_table = _table(meta, "units", where, problems)
    streams = _table(meta, "streams", where, problems)
    names = units_table.get("names", [])
    if not isinstance(names, list) or not all(isinstance(u, str) for u in names):
        raise SessionError(f"{toml_path}: [units] names must be a list of unit names, e.g. {list(UNIT_NAMES)}")
    units = list(names)
    for key, expected in (("acc_units", ACC_UNITS), ("gyro_units", GYRO_UNITS)):
        declared = streams.get(key, expected)
        if declared != expected:
            problems.append(
                f"{toml_path}: [streams] {key} = {declared!r}; gaitsam sessions store {expected} — "
                f"convert the {key[:-6]} columns and declare {key} = {expected!r}"
            )

    subject = None
    if "subject" in files:
        try:
            subject = Subject.load(regular_file(files["subject"], what="subject file"))
        except (SubjectError, InputFileError, FileNotFoundError) as e:
            problems.append(_subject_problem(files["subject"], e))
    check_unit_names(units, subject, str(toml_path), problems)

    imu_files = streams.get("imu", {})
    if not isinstance(imu_files, dict):
        problems.append(f"{toml_path}: [streams] imu must be a table unit = file, e.g. sacrum = 'imu_sacrum.csv'")
        imu_files = {}
    for unit in imu_files:
        if unit not in units:
            problems.append(f"{toml_path}: [streams.imu] {unit} is not one of [units] names {units}")

    imu: dict[str, ImuStream] = {}
    ordered_units = [u for u in UNIT_NAMES if u in units] + [u for u in units if u not in UNIT_NAMES]
    for unit in ordered_units:
        if f"imu/{unit}" not in files:
            continue
        read = _read_imu(files[f"imu/{unit}"], problems)
        if read is not None:
            stream, lines = read
            check_imu(str(files[f"imu/{unit}"]), stream, lines, problems)
            imu[unit] = stream

    belt_speed = _toml_number(_table(meta, "treadmill", where, problems), "belt_speed", "[treadmill]", where, problems)
    if belt_speed is not None and not 0.0 <= belt_speed < 10.0:
        problems.append(f"{toml_path}: [treadmill] belt_speed = {belt_speed!r}; give m/s, 0–10, or omit it")
        belt_speed = None
    cameras: dict[str, np.ndarray | None] = {}
    for cam, value in _table(meta, "cameras", where, problems).items():
        if not isinstance(value, dict):
            problems.append(
                f"{toml_path}: [cameras] {cam} = {value!r}; each camera is a table [cameras.{cam}] (empty when its "
                "pose is unknown)"
            )
            continue
        cameras[cam] = None if not value else _pose_from_toml(value, f"[cameras.{cam}]", problems, where)
    offset = _toml_number(_table(meta, "clock", where, problems), "imu_to_camera_offset", "[clock]", where, problems)

    metadata = dict(sess)
    session = session_type(
        imu=imu,
        markers=MarkerObservations.empty(),
        subject=subject if subject is not None else Subject(),
        metadata=metadata,
        belt_speed=belt_speed,
        cameras=cameras,
        imu_to_camera_offset=offset,
    )
    if "markers" in files:
        read = _read_markers(files["markers"], problems)
        if read is not None:
            obs, lines = read
            check_markers(str(files["markers"]), obs, lines, session if subject is not None else None, problems)
            session.markers = obs

    if "truth" in meta and isinstance(meta["truth"], dict):
        session.truth = _read_truth(files, problems, truth_type)
    if problems:
        raise SessionError(problems)
    session.source_files = files
    release_freed_memory()
    return session


def release_freed_memory() -> None:
    """Hand the memory freed by reading back to the system (glibc only; elsewhere nothing).

    Reading a long session frees far more than it keeps (each block's text), and glibc
    keeps freed pieces between live ones in the process; the batch smoother's workers,
    forked after the load, would each count them.
    """
    import ctypes
    import ctypes.util

    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _toml_number(table: dict, key: str, section: str, where: str, problems: list[str]) -> float | None:
    """``table[key]`` as a float, None when absent; anything but a number (a boolean too) is a problem."""
    try:
        return check_toml_value(table.get(key), float | None, f"{section} {key}", source=where, default=None)
    except ConfigError as e:
        problems.append(str(e))
        return None


def _subject_problem(path: Path, error: SubjectError) -> str:
    message = str(error)
    return message if str(path) in message else f"{path}: {message}"


def _read_truth(files: dict[str, Path], problems: list[str], truth_type: type):
    if "truth/coordinates" not in files:
        return None
    path = files["truth/coordinates"]
    try:
        t, q, missing = read_coordinates(path)
    except MotFileError as e:
        problems.append(str(e))
        return None
    if missing:
        problems.append(f"{path}: line 7: true coordinates missing {missing}; write all 18")
    subject = None
    if "truth/subject" in files:
        try:
            subject = Subject.load(regular_file(files["truth/subject"], what="true subject file"))
        except (SubjectError, InputFileError, FileNotFoundError) as e:
            problems.append(_subject_problem(files["truth/subject"], e))
    sensors: Mapping[str, np.ndarray] = {}
    if "truth/sensors" in files:
        path = files["truth/sensors"]
        try:
            sensors = SensorTruthFile(path)
        except (OSError, ValueError, EOFError) as e:
            problems.append(f"{path}: cannot read the sensor truth ({e}); it must be a numpy .npz")
    return truth_type(t=t, q=q, subject=subject, sensors=sensors)


class SensorTruthFile(Mapping):
    """The arrays of ``truth/sensors.npz``, each read from the file when first used.

    A 10-minute simulation records about 140 MB of sensor truth (poses, IMU signals and
    their noise per sample) that an estimation never reads: only its small entries
    (clock offset, drift, belt speed...) are kept from the start.  Every array is read
    once at load, so that a damaged file is a problem of the load, not of a later use.
    """

    KEEP_BYTES = 1 << 16
    """Arrays up to this size are kept in memory from the load."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._arrays: dict[str, np.ndarray | None] = {}
        with np.load(regular_file(path, what="sensor truth"), allow_pickle=False) as npz:
            for key in npz.files:
                value = npz[key]
                self._arrays[key] = value if value.nbytes <= self.KEEP_BYTES else None

    def __getitem__(self, key: str) -> np.ndarray:
        value = self._arrays[key]
        if value is None:
            try:
                with np.load(regular_file(self.path, what="sensor truth"), allow_pickle=False) as npz:
                    value = npz[key]
            except (OSError, ValueError, EOFError, KeyError) as e:
                raise InputFileError(
                    f"{self.path}: cannot read {key} of the sensor truth ({e}); was the file changed since the "
                    "session was loaded?"
                ) from None
            self._arrays[key] = value
        return value

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)


# ============================================================================ writing
def write_session(session, folder: Path, *, default_name: str) -> None:
    streams: dict = {"imu": {}, "markers": MARKERS_FILE, "acc_units": ACC_UNITS, "gyro_units": GYRO_UNITS}
    for unit, stream in session.imu.items():
        name = f"imu_{unit}.csv"
        columns = [format_floats(stream.t)]
        columns += [format_floats(stream.acc[:, k]) for k in range(3)]
        columns += [format_floats(stream.gyro[:, k]) for k in range(3)]
        write_csv(folder / name, IMU_COLUMNS, columns)
        streams["imu"][unit] = name
    write_markers(folder / MARKERS_FILE, session.markers.sorted())
    session.subject.save(folder / SUBJECT_FILE)

    metadata = {k: _toml_value(v) for k, v in session.metadata.items() if v is not None}
    metadata.setdefault("name", default_name)
    metadata.setdefault("description", "")
    metadata.setdefault("created", _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat())
    metadata["gaitsam_version"] = __version__
    metadata["subject"] = SUBJECT_FILE
    doc: dict = {"session": metadata, "units": {"names": list(session.imu)}, "streams": streams}
    if session.belt_speed is not None:
        doc["treadmill"] = {"belt_speed": float(session.belt_speed)}
    if session.cameras:
        doc["cameras"] = cameras_toml(session.cameras)
    if session.imu_to_camera_offset is not None:
        doc["clock"] = {"imu_to_camera_offset": float(session.imu_to_camera_offset)}
    if session.truth is not None:
        truth = session.truth
        (folder / "truth").mkdir()
        write_coordinates(folder / TRUTH_COORDINATES_FILE, truth.t, truth.q)
        doc["truth"] = {"coordinates": TRUTH_COORDINATES_FILE}
        if truth.sensors:
            with open(folder / TRUTH_SENSORS_FILE, "wb") as f:
                np.savez_compressed(f, **{k: np.asarray(v) for k, v in truth.sensors.items()})
            doc["truth"]["sensors"] = TRUTH_SENSORS_FILE
        if truth.subject is not None:
            truth.subject.save(folder / TRUTH_SUBJECT_FILE)
            doc["truth"]["subject"] = TRUTH_SUBJECT_FILE
    # session.toml last: a folder without it never looks like a session.
    (folder / SESSION_FILE).write_text(tomli_w.dumps(doc), encoding="utf-8")


def cameras_toml(cameras: dict[str, np.ndarray | None]) -> dict:
    out: dict = {}
    for cam, pose in cameras.items():
        if pose is None:
            out[cam] = {}
        else:
            p, q = pose_to_position_quat(np.asarray(pose, dtype=float))
            out[cam] = {"position": p.tolist(), "quaternion": q.tolist()}
    return out


def _toml_value(value):
    """numpy scalars and arrays as plain Python values TOML can hold."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _toml_value(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_toml_value(v) for v in value]
    return value


def write_markers(path: Path, obs: MarkerObservations) -> None:
    columns = [format_floats(obs.t), format_ints(obs.frame), list(obs.camera), list(obs.unit), list(obs.role)]
    columns.append(format_ints(obs.marker_id))
    columns += [format_floats(obs.position[:, k]) for k in range(3)]
    columns += [format_floats(obs.quaternion[:, k]) for k in range(4)]
    columns.append(format_floats(obs.reproj_error, nan_as_empty=True))
    columns += [format_floats(obs.alt_position[:, k], nan_as_empty=True) for k in range(3)]
    columns += [format_floats(obs.alt_quaternion[:, k], nan_as_empty=True) for k in range(4)]
    columns.append(format_floats(obs.alt_reproj_error, nan_as_empty=True))
    corners = obs.corners.reshape(-1, 8)
    columns += [format_floats(corners[:, k], nan_as_empty=True) for k in range(8)]
    write_csv(path, MARKER_COLUMNS, columns)
