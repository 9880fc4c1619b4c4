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

Three seams, three modules below this one: the streams and their merge in time
(:mod:`gaitsam.streams`), the checks they must pass (:mod:`gaitsam.session_checks`),
and the folder's files, read and written (:mod:`gaitsam.session_files`).  Every public
name stays importable from here.  An estimator is given :meth:`Session.input`, a
:class:`SessionInput`: the session without its truth.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from gaitsam.conventions import MARKER_ROLES, N_DOF
from gaitsam.io.atomic import atomic_directory, atomic_write_text, output_lock
from gaitsam.io.files import read_text
from gaitsam.session_checks import check_imu, check_markers, check_unit_names
from gaitsam.session_files import (
    IMU_COLUMNS,
    MARKER_COLUMNS,
    MARKERS_FILE,
    SESSION_FILE,
    SUBJECT_FILE,
    TRUTH_COORDINATES_FILE,
    TRUTH_SENSORS_FILE,
    TRUTH_SUBJECT_FILE,
    SessionError,
    cameras_toml,
    load_session,
    replaceable_session,
    session_files,
    session_input_checksums,
    write_markers,
    write_session,
)
from gaitsam.streams import CameraFrame, ImuSample, ImuStream, MarkerObservations, measurement_stream
from gaitsam.subject import Subject

GAP_FACTOR = 1.5
"""An interval longer than this many nominal periods counts as a gap in the summary."""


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

    def times_on_camera_clock(self) -> np.ndarray:
        """The truth's times on the camera clock, the clock of every estimate.

        A simulated truth is on the IMU clock (the reference); the cameras run
        ``imu_to_camera_offset`` later and ``clock_drift_ppm`` faster (the simulator
        records both among the sensors), and the estimators put the IMU samples on the
        camera clock.  Without those records the truth's own times are returned.
        """
        offset = float(np.asarray(self.sensors.get("imu_to_camera_offset", 0.0)))
        drift = float(np.asarray(self.sensors.get("clock_drift_ppm", 0.0)))
        return np.asarray(self.t, dtype=float) * (1.0 + 1e-6 * drift) + offset


# ============================================================================ session
@dataclass
class SessionInput:
    """What an estimator may read of a trial: streams, subject, calibration, metadata; no truth.

    Attributes
    ----------
    imu : dict of str to ImuStream
        One stream per unit name, in :data:`~gaitsam.conventions.UNIT_NAMES` order.
    markers : MarkerObservations
        All cameras' marker observations, sorted by time.
    subject : Subject
        The calibrated subject (``subject.toml``).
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
        return measurement_stream(self.imu, self.markers)


@dataclass
class Session(SessionInput):
    """One trial: a :class:`SessionInput` and, for simulated sessions, its truth.

    Attributes
    ----------
    truth : SessionTruth or None
        Present for simulated sessions only.  Estimators never read it: they are
        given :meth:`input`; the metrics that compare with it live in
        :mod:`gaitsam.gait` and :mod:`gaitsam.study`.
    """

    truth: SessionTruth | None = None

    def input(self) -> SessionInput:
        """The session without its truth: what an estimator is given."""
        return SessionInput(
            imu=self.imu,
            markers=self.markers,
            subject=self.subject,
            metadata=self.metadata,
            belt_speed=self.belt_speed,
            cameras=self.cameras,
            imu_to_camera_offset=self.imu_to_camera_offset,
        )

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, folder: str | Path) -> Session:
        """Read and validate a session folder; raises :class:`SessionError` listing every problem."""
        return load_session(Path(folder), cls, SessionTruth)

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
            write_session(self, tmp, default_name=folder.name)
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
        doc["cameras"] = cameras_toml(self.cameras)
        with output_lock(folder, what="session folder"):
            write_markers(files["markers"], self.markers.sorted())
            atomic_write_text(files["session"], tomli_w.dumps(doc))
        return folder

    def validate(self) -> list[str]:
        """The problems :meth:`load` would report for this in-memory session (empty when fine)."""
        problems: list[str] = []
        check_unit_names(list(self.imu), self.subject, SESSION_FILE, problems)
        for unit, stream in self.imu.items():
            lines = np.arange(2, len(stream) + 2)
            check_imu(f"imu_{unit}.csv", stream, lines, problems)
        # Line numbers are those of the file save() would write (rows sorted by time).
        check_markers(MARKERS_FILE, self.markers.sorted(), np.arange(2, len(self.markers) + 2), self, problems)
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


__all__ = [
    "IMU_COLUMNS",
    "MARKERS_FILE",
    "MARKER_COLUMNS",
    "SESSION_FILE",
    "SUBJECT_FILE",
    "TRUTH_COORDINATES_FILE",
    "TRUTH_SENSORS_FILE",
    "TRUTH_SUBJECT_FILE",
    "CameraFrame",
    "ImuSample",
    "ImuStream",
    "MarkerObservations",
    "Session",
    "SessionError",
    "SessionInput",
    "SessionTruth",
    "replaceable_session",
    "session_files",
    "session_input_checksums",
]
