"""`Session`: one trial's measurements, subject and metadata in one readable folder.

A session folder (documented field by field in ``docs/file-formats.md``)::

    walk01/
      session.toml          metadata, unit names, file list, declared units
      subject.toml          the (calibrated) Subject
      imu_sacrum.csv        t,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z   (s, m/s², rad/s)
      imu_heel_r.csv
      imu_heel_l.csv
      markers.csv           one row per (camera, marker, frame): pose in R0 and quality
      truth/                only for simulated sessions
        coordinates.mot     true q (OpenSim .mot, inDegrees=yes)
        sensors.npz         whatever sensor truth the simulator recorded
        subject.toml        the true subject (differs from the calibrated one)

Each stream keeps its own timestamps; nothing is resampled.  :meth:`Session.load`
validates everything before returning, and every problem is a
:class:`SessionError` naming the file, the line and the fix.
:meth:`Session.save` builds the folder aside and renames it into place.
"""

from __future__ import annotations

import datetime as _dt
import heapq
import itertools
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from gaitsam import __version__
from gaitsam.checks import (  # noqa: F401  (the unit thresholds, importable from here as before)
    ACC_IN_G_RANGE,
    ACC_NO_GRAVITY_MAX,
    GYRO_DEG_S_THRESHOLD,
    imu_unit_problems,
    marker_unit_problems,
)
from gaitsam.config import ConfigError, check_toml_value
from gaitsam.conventions import (
    ACC_UNITS,
    GYRO_UNITS,
    MARKER_ROLES,
    N_DOF,
    UNIT_NAMES,
    pose_from_position_quat,
    pose_to_position_quat,
)
from gaitsam.io.atomic import atomic_directory, atomic_write_text, folder_files, output_lock
from gaitsam.io.files import InputFileError, file_sha256, read_text, regular_file
from gaitsam.io.opensim import MotFileError, read_coordinates, write_coordinates
from gaitsam.io.tables import CsvTable, describe_rows, format_floats, format_ints, read_csv, write_csv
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

QUATERNION_NORM_TOLERANCE = 1e-3
GAP_FACTOR = 1.5
"""An interval longer than this many nominal periods counts as a gap in the summary."""


class SessionError(ValueError):
    """A session that cannot be loaded or saved.

    ``problems`` lists every problem found, each naming the file, the line and
    the fix; the message is all of them, one per line.
    """

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


# ============================================================================ streams
@dataclass
class ImuStream:
    """One unit's IMU samples, in the IMU frame.

    Attributes
    ----------
    t : (N,) array
        Sample times (s), strictly increasing.
    acc : (N, 3) array
        Accelerometer specific force (m/s²), gravity included (paper Eq. 1).
    gyro : (N, 3) array
        Gyroscope angular rate (rad/s).
    """

    t: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        self.acc = np.asarray(self.acc, dtype=float).reshape(-1, 3)
        self.gyro = np.asarray(self.gyro, dtype=float).reshape(-1, 3)
        if not (self.acc.shape[0] == self.gyro.shape[0] == self.t.size):
            raise ValueError(
                f"ImuStream: t has {self.t.size} samples, acc {self.acc.shape[0]}, gyro {self.gyro.shape[0]}"
            )

    def __len__(self) -> int:
        return self.t.size


@dataclass
class MarkerObservations:
    """Marker pose observations, one row per (camera, marker, frame), as numpy columns.

    Attributes
    ----------
    t : (N,) array
        Camera frame time (s).
    frame : (N,) int array
        Capture index (shared by synchronised cameras).
    camera, unit, role : (N,) str arrays
        Camera name, VIMU name (:data:`~gaitsam.conventions.UNIT_NAMES`) and marker
        role (:data:`~gaitsam.conventions.MARKER_ROLES`).
    marker_id : (N,) int array
        ArUco id.
    position : (N, 3) array
        Marker centre in R0 (m).
    quaternion : (N, 4) array
        Marker orientation in R0, (w, x, y, z).
    reproj_error : (N,) array
        RMS reprojection error of the chosen pose (px); NaN when unknown.
    alt_position, alt_quaternion, alt_reproj_error :
        The second solution of the planar pose problem (IPPE), NaN when absent.
    corners : (N, 4, 2) array
        Detected image corners (px), OpenCV order; NaN when absent.
    """

    t: np.ndarray
    frame: np.ndarray
    camera: np.ndarray
    unit: np.ndarray
    role: np.ndarray
    marker_id: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    reproj_error: np.ndarray | None = None
    alt_position: np.ndarray | None = None
    alt_quaternion: np.ndarray | None = None
    alt_reproj_error: np.ndarray | None = None
    corners: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        n = self.t.size
        self.frame = np.asarray(self.frame, dtype=np.int64).reshape(-1)
        self.camera = np.asarray(self.camera, dtype=str).reshape(-1)
        self.unit = np.asarray(self.unit, dtype=str).reshape(-1)
        self.role = np.asarray(self.role, dtype=str).reshape(-1)
        self.marker_id = np.asarray(self.marker_id, dtype=np.int64).reshape(-1)
        self.position = np.asarray(self.position, dtype=float).reshape(n, 3)
        self.quaternion = np.asarray(self.quaternion, dtype=float).reshape(n, 4)

        def optional(value, shape):
            return np.full(shape, np.nan) if value is None else np.asarray(value, dtype=float).reshape(shape)

        self.reproj_error = optional(self.reproj_error, (n,))
        self.alt_position = optional(self.alt_position, (n, 3))
        self.alt_quaternion = optional(self.alt_quaternion, (n, 4))
        self.alt_reproj_error = optional(self.alt_reproj_error, (n,))
        self.corners = optional(self.corners, (n, 4, 2))
        for name in ("frame", "camera", "unit", "role", "marker_id"):
            if getattr(self, name).size != n:
                raise ValueError(f"MarkerObservations: {name} has {getattr(self, name).size} rows, t has {n}")

    _COLUMNS = (
        "t",
        "frame",
        "camera",
        "unit",
        "role",
        "marker_id",
        "position",
        "quaternion",
        "reproj_error",
        "alt_position",
        "alt_quaternion",
        "alt_reproj_error",
        "corners",
    )

    @classmethod
    def empty(cls) -> MarkerObservations:
        return cls(np.zeros(0), np.zeros(0), [], [], [], np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))

    @classmethod
    def concatenate(cls, parts: list[MarkerObservations]) -> MarkerObservations:
        """All rows of ``parts`` in one table (in the given order; see :meth:`sorted`)."""
        if not parts:
            return cls.empty()
        return cls(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in cls._COLUMNS})

    def __len__(self) -> int:
        return self.t.size

    def select(self, index: np.ndarray | slice) -> MarkerObservations:
        """The rows picked by a boolean mask, an index array or a slice."""
        return MarkerObservations(**{name: getattr(self, name)[index] for name in self._COLUMNS})

    __getitem__ = select

    def for_unit(self, unit: str) -> MarkerObservations:
        return self.select(self.unit == unit)

    def for_camera(self, camera: str) -> MarkerObservations:
        return self.select(self.camera == camera)

    def camera_names(self) -> list[str]:
        """Camera names in order of first appearance."""
        names, first = np.unique(self.camera, return_index=True)
        return [str(n) for n in names[np.argsort(first)]]

    def poses(self) -> np.ndarray:
        """``w_T_marker`` of every row as ``(N, 4, 4)`` transforms."""
        return pose_from_position_quat(self.position, self.quaternion)

    def frames(self) -> Iterator[CameraFrame]:
        """One :class:`CameraFrame` per (camera, frame), in time order (ties by camera name)."""
        if not len(self):
            return
        order = np.lexsort((self.frame, self.camera, self.t))
        rows = self.select(order)
        key_change = (rows.camera[1:] != rows.camera[:-1]) | (rows.frame[1:] != rows.frame[:-1])
        starts = np.concatenate([[0], np.flatnonzero(key_change) + 1, [len(rows)]])
        for a, b in itertools.pairwise(starts.tolist()):
            yield CameraFrame(t=float(rows.t[a]), camera=str(rows.camera[a]), observations=rows.select(slice(a, b)))

    def sorted(self) -> MarkerObservations:
        """Rows in file order: by time, camera, unit, role."""
        unit_rank = np.array([_rank(u, UNIT_NAMES) for u in self.unit], dtype=np.int64)
        role_rank = np.array([_rank(r, MARKER_ROLES) for r in self.role], dtype=np.int64)
        return self.select(np.lexsort((self.marker_id, role_rank, unit_rank, self.camera, self.t)))


def _rank(name: str, order: tuple[str, ...]) -> int:
    return order.index(name) if name in order else len(order)


@dataclass
class ImuSample:
    """One IMU sample of one unit, as the online estimators consume it."""

    t: float
    unit: str
    acc: np.ndarray
    gyro: np.ndarray


@dataclass
class CameraFrame:
    """Everything one camera saw in one frame (possibly several markers and units)."""

    t: float
    camera: str
    observations: MarkerObservations


@dataclass
class SessionTruth:
    """The truth of a simulated session.

    Attributes
    ----------
    t : (N,) array
        Times of the true coordinates (s).
    q : (N, 18) array
        True coordinates, gaitsam order, SI, OpenSim signs.
    subject : Subject or None
        The true subject (the session's own subject is the calibrated one).
    sensors : dict of str to array
        Whatever sensor truth the simulator recorded (unit poses, velocities, noise-free
        IMU signals...), stored as ``truth/sensors.npz``.
    """

    t: np.ndarray
    q: np.ndarray
    subject: Subject | None = None
    sensors: dict[str, np.ndarray] = field(default_factory=dict)


# ============================================================================ session
@dataclass
class Session:
    """One trial: per-unit IMU streams, marker observations, subject and metadata.

    Attributes
    ----------
    imu : dict of str to ImuStream
        One stream per unit name, in :data:`~gaitsam.conventions.UNIT_NAMES` order.
    markers : MarkerObservations
        All cameras' marker observations, sorted by time.
    subject : Subject
        The calibrated subject (``subject.toml``).
    truth : SessionTruth or None
        Present for simulated sessions only.  Estimators never read it.
    metadata : dict
        ``name``, ``description``, ``created`` (ISO 8601), ``gaitsam_version`` and any
        other key of the ``[session]`` table.
    belt_speed : float or None
        Treadmill belt speed (m/s); None for overground walking.
    cameras : dict of str to (4, 4) array or None
        Camera names and, when known, their pose ``w_T_camera`` in R0.
    imu_to_camera_offset : float or None
        Clock offset (s) to add to IMU times to express them on the camera clock, when
        it was calibrated.  Recorded only: :meth:`measurement_stream` does not apply it.
    source_files : dict of str to Path
        The files :meth:`load` read, by role (:func:`session_files`); empty for a
        session built in memory.
    """

    imu: dict[str, ImuStream]
    markers: MarkerObservations
    subject: Subject
    truth: SessionTruth | None = None
    metadata: dict = field(default_factory=dict)
    belt_speed: float | None = None
    cameras: dict[str, np.ndarray | None] = field(default_factory=dict)
    imu_to_camera_offset: float | None = None
    source_files: dict[str, Path] = field(default_factory=dict)

    @property
    def unit_names(self) -> list[str]:
        return list(self.imu)

    @property
    def name(self) -> str:
        return str(self.metadata.get("name", ""))

    # ------------------------------------------------------------------ streaming
    def measurement_stream(self) -> Iterator[ImuSample | CameraFrame]:
        """All IMU samples and camera frames merged in time order.

        Ties go to the IMU samples first (in unit order), then camera frames (by camera
        name).  Each item keeps its stream's own timestamp; nothing is resampled.
        """
        sources: list[Iterator[tuple[float, int, int, ImuSample | CameraFrame]]] = []
        for k, (unit, stream) in enumerate(self.imu.items()):
            sources.append(_imu_items(unit, stream, k))
        sources.append((f.t, 1, 0, f) for f in self.markers.frames())
        for _, _, _, item in heapq.merge(*sources, key=lambda x: (x[0], x[1], x[2])):
            yield item

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, folder: str | Path) -> Session:
        """Read and validate a session folder; raises :class:`SessionError` listing every problem."""
        return _load(Path(folder))

    def save(self, folder: str | Path, *, overwrite: bool = True) -> Path:
        """Write the session folder atomically (built aside, then renamed into place).

        The session is validated first with the same checks as :meth:`load`, so what
        is saved always loads.  Returns the folder.
        """
        folder = Path(folder)
        problems = self.validate()
        if problems:
            raise SessionError(problems)
        # An existing folder is replaced only when it holds nothing but a session's files.
        with atomic_directory(folder, overwrite=overwrite, replaceable=replaceable_session) as tmp:
            _write(self, tmp, default_name=folder.name)
        return folder

    def update_markers(self, folder: str | Path) -> Path:
        """Replace only the marker stream and ``[cameras]`` of the session saved in ``folder``.

        The session is validated first.  The marker file ``session.toml`` names and
        ``session.toml`` itself are each replaced atomically; every other file of the
        folder (IMU streams, subject, truth, videos, notes) is left as it is.
        """
        folder = Path(folder)
        problems = self.validate()
        if problems:
            raise SessionError(problems)
        files = session_files(folder)
        doc = tomllib.loads(read_text(files["session"], what="session file"))
        doc["cameras"] = _cameras_toml(self.cameras)
        with output_lock(folder, what="session folder"):
            _write_markers(files["markers"], self.markers.sorted())
            atomic_write_text(files["session"], tomli_w.dumps(doc))
        return folder

    def validate(self) -> list[str]:
        """The problems :meth:`load` would report for this in-memory session (empty when fine)."""
        problems: list[str] = []
        _check_unit_names(list(self.imu), self.subject, SESSION_FILE, problems)
        for unit, stream in self.imu.items():
            lines = np.arange(2, len(stream) + 2)
            _check_imu(f"imu_{unit}.csv", stream, lines, problems)
        # Line numbers are those of the file save() would write (rows sorted by time).
        _check_markers(MARKERS_FILE, self.markers.sorted(), np.arange(2, len(self.markers) + 2), self, problems)
        if self.truth is not None:
            t = np.asarray(self.truth.t, dtype=float)
            q = np.asarray(self.truth.q, dtype=float)
            if t.ndim != 1 or q.shape != (t.size, N_DOF):
                problems.append(
                    f"{TRUTH_COORDINATES_FILE}: truth q has shape {q.shape}; it needs ({t.size}, {N_DOF}) for "
                    f"{t.size} times, gaitsam coordinate order"
                )
            elif not (np.isfinite(q).all() and np.isfinite(t).all() and np.all(np.diff(t) > 0)):
                problems.append(f"{TRUTH_COORDINATES_FILE}: truth t must increase and t, q be finite")
        return problems

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        """Streams, rates, durations, gaps and occlusion, as plain numbers (``gaitsam info``).

        Rates are ``1 / median(dt)``; a gap is an interval longer than
        :data:`GAP_FACTOR` nominal periods.  A unit's occlusion is the percentage of
        camera frames (capture indices from the first to the last in ``markers.csv``)
        in which no camera saw any of its markers; per role likewise.
        """
        streams: dict[str, dict] = {}
        for unit, stream in self.imu.items():
            streams[f"imu_{unit}"] = {"file": f"imu_{unit}.csv", "rows": len(stream), **_timing(stream.t)}
        cameras = {}
        for camera in self.markers.camera_names():
            obs = self.markers.for_camera(camera)
            frame_times = np.unique(obs.t)
            cameras[camera] = {"frames": int(np.unique(obs.frame).size), **_timing(frame_times)}
        streams["markers"] = {"file": MARKERS_FILE, "rows": len(self.markers), "cameras": cameras}

        occlusion: dict[str, dict] = {}
        if len(self.markers):
            all_frames = np.arange(self.markers.frame.min(), self.markers.frame.max() + 1)
            n_frames = all_frames.size
            for unit in self.imu:
                obs = self.markers.for_unit(unit)
                entry = {"any": 100.0 * (1.0 - np.unique(obs.frame).size / n_frames)}
                for role in MARKER_ROLES:
                    seen = np.unique(obs.frame[obs.role == role]).size
                    entry[role] = 100.0 * (1.0 - seen / n_frames)
                occlusion[unit] = entry
        else:
            n_frames = 0
        return {
            "name": self.name,
            "description": str(self.metadata.get("description", "")),
            "created": str(self.metadata.get("created", "")),
            "units": list(self.imu),
            "subject": self.subject.name,
            "belt_speed": self.belt_speed,
            "cameras": list(self.cameras) or self.markers.camera_names(),
            "streams": streams,
            "camera_frames": int(n_frames),
            "occlusion_percent": occlusion,
            "truth": self.truth is not None,
        }


def _imu_items(unit: str, stream: ImuStream, rank: int) -> Iterator[tuple[float, int, int, ImuSample]]:
    for i, t in enumerate(stream.t.tolist()):
        yield t, 0, rank, ImuSample(t=t, unit=unit, acc=stream.acc[i], gyro=stream.gyro[i])


def _timing(t: np.ndarray) -> dict:
    if t.size < 2:
        return {"rate_hz": None, "duration_s": 0.0, "start_s": float(t[0]) if t.size else None, "gaps": {}}
    dt = np.diff(t)
    period = float(np.median(dt))
    gaps = dt[dt > GAP_FACTOR * period]
    return {
        "rate_hz": 1.0 / period,
        "duration_s": float(t[-1] - t[0]),
        "start_s": float(t[0]),
        "gaps": {"count": int(gaps.size), "longest_s": float(gaps.max()) if gaps.size else 0.0},
    }


# ============================================================================ checks
def _check_unit_names(units: list[str], subject: Subject | None, where: str, problems: list[str]) -> None:
    for unit in units:
        if unit not in UNIT_NAMES:
            problems.append(f"{where}: [units] names: unknown unit {unit!r}; gaitsam's units are {list(UNIT_NAMES)}")
        elif subject is not None and unit not in subject.units:
            problems.append(f"{where}: unit {unit!r} has no placement in the subject file; add [units.{unit}] to it")
    if not units:
        problems.append(f"{where}: [units] names is empty; list the units, e.g. {list(UNIT_NAMES)}")


def _check_times(file: str, t: np.ndarray, lines: np.ndarray, problems: list[str], what: str = "t") -> None:
    finite = np.isfinite(t)
    if finite.all() and t.size > 1:
        dt = np.diff(t)
        duplicated = np.flatnonzero(dt == 0) + 1
        backwards = np.flatnonzero(dt < 0) + 1
        if duplicated.size:
            problems.append(
                f"{file}: {describe_rows(lines[duplicated])}: duplicated {what} (same as the previous row, "
                f"e.g. {float(t[duplicated[0]])!r}); remove the repeated row"
            )
        if backwards.size:
            problems.append(
                f"{file}: {describe_rows(lines[backwards])}: {what} goes back in time (e.g. {float(t[backwards[0]])!r} "
                f"after {float(t[backwards[0] - 1])!r}); sort the rows by time"
            )


def _check_imu(file: str, stream: ImuStream, lines: np.ndarray, problems: list[str]) -> None:
    if len(stream) == 0:
        problems.append(f"{file}: line 2: the stream is empty; give at least two samples or drop the unit")
        return
    for name, values in (("t", stream.t[:, None]), ("acc", stream.acc), ("gyro", stream.gyro)):
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            problems.append(
                f"{file}: {describe_rows(lines[bad])}: {name} is empty, NaN or infinite; "
                "every sample needs t and all six channels — delete or fill the rows"
            )
    _check_times(file, stream.t, lines, problems)
    # Units any recording must have (m/s², rad/s, seconds): gaitsam.checks.
    if all(np.isfinite(v).all() for v in (stream.t, stream.acc, stream.gyro)):
        problems.extend(imu_unit_problems(file, stream.t, stream.acc, stream.gyro, lines))


def _check_markers(
    file: str, obs: MarkerObservations, lines: np.ndarray, session: Session | None, problems: list[str]
) -> None:
    if len(obs) == 0:
        problems.append(
            f"{file}: line 2: no marker observations; a session needs at least one camera frame with a marker"
        )
        return
    units = list(session.imu) if session is not None else list(UNIT_NAMES)
    unknown_unit = np.flatnonzero(~np.isin(obs.unit, units))
    if unknown_unit.size:
        problems.append(
            f"{file}: {describe_rows(lines[unknown_unit])}: unknown unit {str(obs.unit[unknown_unit[0]])!r}; "
            f"the session's units are {units} (session.toml [units] names)"
        )
    unknown_role = np.flatnonzero(~np.isin(obs.role, MARKER_ROLES))
    if unknown_role.size:
        problems.append(
            f"{file}: {describe_rows(lines[unknown_role])}: unknown marker role {str(obs.role[unknown_role[0]])!r}; "
            f"roles are {list(MARKER_ROLES)}"
        )
    no_camera = np.flatnonzero(obs.camera == "")
    if no_camera.size:
        problems.append(f"{file}: {describe_rows(lines[no_camera])}: camera is empty; name the camera")
    if session is not None and session.cameras:
        unknown_camera = np.flatnonzero(~np.isin(obs.camera, list(session.cameras)) & (obs.camera != ""))
        if unknown_camera.size:
            problems.append(
                f"{file}: {describe_rows(lines[unknown_camera])}: camera {str(obs.camera[unknown_camera[0]])!r} is not "
                f"declared in session.toml [cameras] ({list(session.cameras)})"
            )
    if session is not None:
        wrong = np.zeros(len(obs), dtype=bool)
        for unit_name, placement in session.subject.units.items():
            for role, expected in placement.marker_ids.items():
                wrong |= (obs.unit == unit_name) & (obs.role == role) & (obs.marker_id != expected)
        wrong_id = np.flatnonzero(wrong)
        if wrong_id.size:
            i = wrong_id[0]
            problems.append(
                f"{file}: {describe_rows(lines[wrong_id])}: marker_id {obs.marker_id[i]} does not match the "
                f"subject's id for {obs.unit[i]}/{obs.role[i]}; fix the id or the subject's marker_ids"
            )
    for name, values in (("t", obs.t[:, None]), ("position", obs.position), ("quaternion", obs.quaternion)):
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            problems.append(
                f"{file}: {describe_rows(lines[bad])}: {name} is empty, NaN or infinite; a row is one seen marker — "
                "delete rows of unseen markers"
            )
    problems.extend(marker_unit_problems(file, obs.t, obs.camera, obs.position))
    norm = np.linalg.norm(obs.quaternion, axis=1)
    bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE))
    if bad.size:
        problems.append(
            f"{file}: {describe_rows(lines[bad])}: quaternion (qw, qx, qy, qz) has norm {norm[bad[0]]:.4f}; "
            "give unit quaternions, scalar first"
        )
    if np.isfinite(obs.t).all():
        backwards = np.flatnonzero(np.diff(obs.t) < 0) + 1
        if backwards.size:
            problems.append(
                f"{file}: {describe_rows(lines[backwards])}: t goes back in time (e.g. {float(obs.t[backwards[0]])!r} "
                f"after {float(obs.t[backwards[0] - 1])!r}); sort the rows by t"
            )
        # Per camera: one time per frame, frames and times increasing together, no marker twice.
        for camera in (str(c) for c in np.unique(obs.camera)):
            rows = np.flatnonzero(obs.camera == camera)
            order = rows[np.lexsort((obs.t[rows], obs.frame[rows]))]
            f, t = obs.frame[order], obs.t[order]
            same_frame = f[1:] == f[:-1]
            mixed = order[1:][same_frame & (t[1:] != t[:-1])]
            if mixed.size:
                problems.append(
                    f"{file}: {describe_rows(lines[np.sort(mixed)])}: camera {camera!r}: these rows have another t than "
                    f"the other rows of their frame (e.g. frame {obs.frame[mixed[0]]}); all rows of one frame share "
                    "its time"
                )
            frame_t = t[np.r_[True, ~same_frame]]
            frame_rows = order[np.r_[True, ~same_frame]]
            not_after = frame_rows[1:][np.diff(frame_t) <= 0]
            if not_after.size:
                problems.append(
                    f"{file}: {describe_rows(lines[np.sort(not_after)])}: camera {camera!r} frame "
                    f"{obs.frame[not_after[0]]} is not later than the previous frame; a later frame needs a "
                    "later t (duplicated or swapped frame)"
                )
            key = np.stack([obs.frame[rows], obs.marker_id[rows]], axis=1)
            _, first = np.unique(key, axis=0, return_index=True)
            repeated = np.setdiff1d(np.arange(rows.size), first)
            if repeated.size:
                problems.append(
                    f"{file}: {describe_rows(lines[np.sort(rows[repeated])])}: camera {camera!r} sees marker "
                    f"{obs.marker_id[rows[repeated[0]]]} twice in frame {obs.frame[rows[repeated[0]]]}; keep one row"
                )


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
        if not isinstance(name, str) or not name:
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
def _read_table(path: Path, columns: tuple[str, ...], problems: list[str]) -> CsvTable | None:
    try:
        table = read_csv(path)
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
    table = _read_table(path, MARKER_COLUMNS, problems)
    if table is None:
        return None
    f = {c: table.float_column(c, required=False, problems=problems) for c in _MARKER_REQUIRED_FLOATS}
    g = {c: table.float_column(c, required=False, problems=problems) for c in _MARKER_OPTIONAL_FLOATS}
    obs = MarkerObservations(
        t=f["t"],
        frame=table.int_column("frame", problems),
        camera=table.text_column("camera"),
        unit=table.text_column("unit"),
        role=table.text_column("role"),
        marker_id=table.int_column("marker_id", problems),
        position=np.column_stack([f["px"], f["py"], f["pz"]]),
        quaternion=np.column_stack([f["qw"], f["qx"], f["qy"], f["qz"]]),
        reproj_error=g["reproj_error"],
        alt_position=np.column_stack([g["alt_px"], g["alt_py"], g["alt_pz"]]),
        alt_quaternion=np.column_stack([g["alt_qw"], g["alt_qx"], g["alt_qy"], g["alt_qz"]]),
        alt_reproj_error=g["alt_reproj_error"],
        corners=np.column_stack([g[f"c{k}{a}"] for k in range(4) for a in "xy"]).reshape(-1, 4, 2),
    )
    return obs, table.lines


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


def _load(folder: Path) -> Session:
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
    _check_unit_names(units, subject, str(toml_path), problems)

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
            _check_imu(str(files[f"imu/{unit}"]), stream, lines, problems)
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
    session = Session(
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
            _check_markers(str(files["markers"]), obs, lines, session if subject is not None else None, problems)
            session.markers = obs

    if "truth" in meta and isinstance(meta["truth"], dict):
        session.truth = _read_truth(files, problems)
    if problems:
        raise SessionError(problems)
    session.source_files = files
    return session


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


def _read_truth(files: dict[str, Path], problems: list[str]) -> SessionTruth | None:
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
    sensors: dict[str, np.ndarray] = {}
    if "truth/sensors" in files:
        path = files["truth/sensors"]
        try:
            with np.load(regular_file(path, what="sensor truth"), allow_pickle=False) as npz:
                sensors = {k: npz[k] for k in npz.files}
        except (OSError, ValueError, EOFError) as e:
            problems.append(f"{path}: cannot read the sensor truth ({e}); it must be a numpy .npz")
    return SessionTruth(t=t, q=q, subject=subject, sensors=sensors)


# ============================================================================ writing
def _write(session: Session, folder: Path, *, default_name: str) -> None:
    streams: dict = {"imu": {}, "markers": MARKERS_FILE, "acc_units": ACC_UNITS, "gyro_units": GYRO_UNITS}
    for unit, stream in session.imu.items():
        name = f"imu_{unit}.csv"
        columns = [format_floats(stream.t)]
        columns += [format_floats(stream.acc[:, k]) for k in range(3)]
        columns += [format_floats(stream.gyro[:, k]) for k in range(3)]
        write_csv(folder / name, IMU_COLUMNS, columns)
        streams["imu"][unit] = name
    _write_markers(folder / MARKERS_FILE, session.markers.sorted())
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
        doc["cameras"] = _cameras_toml(session.cameras)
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


def _cameras_toml(cameras: dict[str, np.ndarray | None]) -> dict:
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


def _write_markers(path: Path, obs: MarkerObservations) -> None:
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
