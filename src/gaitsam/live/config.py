"""The lab config: one TOML file naming the streams, cameras, calibration files and method of a live session.

The format is documented field by field in ``docs/live-lab.md``; a short example::

    [session]
    folder = "sessions/walk01"      # written while the subject walks; must not exist yet
    subject = "subject.toml"        # the calibrated subject (units, bracelets, marker ids)
    belt_speed = 1.1                # optional: treadmill belt speed (m/s)
    imu_to_camera_offset = 0.015    # optional (s), from `gaitsam calibrate unit`

    [method]
    name = "fixed-lag"              # fixed-lag, isam2, ekf-ca or ekf-fs

    [imu.sacrum]
    stream = "imu_sacrum"           # LSL stream name, one stream per unit

    [cameras.cam0]
    calibration = "cam0.yml"        # intrinsics and pose in R0
    source = 0                      # a USB camera index, a video file or a stream URL

Relative paths are read from the lab config's own folder.  Every problem found is
reported at once, each naming the file, the field and the fix (:class:`LabConfigError`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gaitsam.conventions import ACC_UNITS, GRAVITY_MAGNITUDE, GYRO_UNITS, UNIT_NAMES

ACC_UNIT_SCALE: dict[str, float] = {ACC_UNITS: 1.0, "g": GRAVITY_MAGNITUDE}
"""Accelerometer units an IMU stream may publish, and the factor to m/s²."""
GYRO_UNIT_SCALE: dict[str, float] = {GYRO_UNITS: 1.0, "deg/s": math.pi / 180.0}
"""Gyroscope units an IMU stream may publish, and the factor to rad/s."""
ONLINE_METHODS: tuple[str, ...] = ("fixed-lag", "isam2", "ekf-ca", "ekf-fs")
"""Estimators with an online form (``Estimator.online``)."""
IMU_CHANNEL_LABELS: tuple[str, ...] = ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")
"""The six channels of an IMU stream, in the order gaitsam reads them."""


class LabConfigError(ValueError):
    """A lab config that cannot be used; ``problems`` lists every problem, each with its fix."""

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


@dataclass
class ImuStreamConfig:
    """One unit's IMU stream on LSL.

    Attributes
    ----------
    unit : str
        ``sacrum``, ``heel_r`` or ``heel_l``.
    stream : str
        LSL stream name.
    source_id : str
        LSL source id; when given, only that device's stream is accepted.
    acc_units, gyro_units : str
        What the stream publishes (``m/s^2`` or ``g``; ``rad/s`` or ``deg/s``).
    channels : list of int or None
        Indices of acc_x, acc_y, acc_z, gyro_x, gyro_y, gyro_z in the stream's
        channels; None: found from the stream's channel labels, else 0–5.
    """

    unit: str
    stream: str
    source_id: str = ""
    acc_units: str = ACC_UNITS
    gyro_units: str = GYRO_UNITS
    channels: list[int] | None = None

    @property
    def acc_scale(self) -> float:
        return ACC_UNIT_SCALE[self.acc_units]

    @property
    def gyro_scale(self) -> float:
        return GYRO_UNIT_SCALE[self.gyro_units]


@dataclass
class CameraConfig:
    """One camera.

    Attributes
    ----------
    name : str
        Camera name (the ``camera`` column of ``markers.csv``).
    calibration : Path
        OpenCV camera YAML with its pose in R0 (``gaitsam world-frame``).
    source : int or str
        A USB camera index, a video file, or a URL OpenCV opens.
    frame_stream : str
        Optional LSL stream of frame times (one sample per frame, its timestamp the
        capture time, its value the frame number), as camera-sync software and
        ``gaitsam replay`` publish; each decoded frame takes the time of its trigger.
    latency_s : float
        For frames stamped on arrival (no ``frame_stream``, not a file): the delay from
        exposure to arrival, subtracted from the arrival time.
    """

    name: str
    calibration: Path
    source: int | str
    frame_stream: str = ""
    latency_s: float = 0.0

    @property
    def is_file(self) -> bool:
        return isinstance(self.source, str) and Path(self.source).suffix != "" and "://" not in self.source


@dataclass
class DetectionConfig:
    """How each camera's worker detects the bracelets (see :class:`gaitsam.vision.detect.MarkerDetector`)."""

    dictionary: str = "DICT_4X4_50"
    roi_tracking: bool = True
    downscale: float = 1.0
    corner_refinement: str = "edges"
    processes: bool = True
    """One process per camera (the corner refinement is numpy code holding the GIL); false: threads."""
    nice: int = 0
    """Added to the worker processes' niceness (0: unchanged).  On a computer that runs nothing else,
    a few steps let the estimator, which can only be late, come first, and a worker behind passes over
    frames before detecting them; beside other busy programs the workers starve (measured: at +5 under
    a load of 9 on 2 cores, a sixth of the frames were detected)."""


@dataclass
class TimingConfig:
    """How long the live chain waits, and how often it writes.

    Attributes
    ----------
    reorder_guard_s : float
        A detected frame waits until the LSL clock is this far past its capture time,
        so that every other camera's earlier frame has been announced.
    imu_wait_s : float
        A frame waits for each IMU stream to reach its time, at most this long after
        its capture; then it goes on without (counted as ``frames_before_imu``).
    frame_wait_s : float
        A frame whose detection has not come back this long after capture stops
        holding later frames back; if it comes later it is late (recorded, not estimated).
    max_frame_age_s : float
        A worker skips the detection of a frame already this old when it is decoded
        (counted per camera as ``skipped``), so a slow machine falls behind by frames,
        not by ever-growing latency.
    decimate_after_s : float
        A capture released this long after it was taken (the estimator is behind) is
        recorded but not estimated when the capture before it was estimated: the
        estimator goes on at half the camera rate until it has caught up
        (``frames_not_estimated_by_reason.decimated``).
    max_estimate_age_s : float
        A capture released this long after it was taken restarts the estimator, and
        captures are recorded but not estimated until one is released within half of
        it (``frames_not_estimated_by_reason.dropped``,
        ``estimator_catch_up_restarts``): the last resort of a loop far behind.
    flush_interval_s, fsync_interval_s : float
        The session files are appended every ``flush_interval_s`` and forced to disk
        every ``fsync_interval_s``.
    """

    reorder_guard_s: float = 0.005
    imu_wait_s: float = 0.05
    frame_wait_s: float = 0.25
    max_frame_age_s: float = 0.5
    decimate_after_s: float = 0.1
    max_estimate_age_s: float = 1.0
    flush_interval_s: float = 0.25
    fsync_interval_s: float = 1.0


@dataclass
class DisplayConfig:
    """What the operator sees: printed angles and the browser view."""

    print_interval_s: float = 1.0
    view: bool = True
    view_address: str = "127.0.0.1"
    view_port: int = 8765
    view_history_s: float = 5.0
    view_rate_hz: float = 20.0


@dataclass
class LabConfig:
    """A parsed lab config (see the module docstring and ``docs/live-lab.md``)."""

    path: Path
    session_folder: Path
    subject: Path
    imu: dict[str, ImuStreamConfig]
    cameras: dict[str, CameraConfig]
    method: str = "fixed-lag"
    method_config: Path | None = None
    method_overrides: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    description: str = ""
    belt_speed: float | None = None
    imu_to_camera_offset: float | None = None
    lsl_api_config: Path | None = None
    clock_sync: bool = True
    resolve_timeout_s: float = 30.0
    outlet_name: str = "gaitsam"
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    display: DisplayConfig = field(default_factory=DisplayConfig)


# ============================================================================ reading
_TOP_LEVEL = ("session", "method", "lsl", "imu", "cameras", "detection", "timing", "display")


def load_lab_config(path: str | Path, *, session_folder: str | Path | None = None) -> LabConfig:
    """Read and check a lab config; ``session_folder`` replaces ``[session] folder``.

    Raises
    ------
    LabConfigError
        Listing every problem, each naming the file, the field and the fix.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LabConfigError(f"{path}: lab config not found") from None
    except tomllib.TOMLDecodeError as e:
        raise LabConfigError(f"{path}: not valid TOML ({e}); fix the syntax at that line") from None
    reader = _Reader(path)
    return reader.lab(doc, session_folder)


class _Reader:
    """Collects every problem of one lab config while reading it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.base = path.parent
        self.problems: list[str] = []

    def problem(self, where: str, message: str) -> None:
        self.problems.append(f"{self.path}: {where}: {message}")

    def table(self, doc: dict, key: str, *, required: bool = False) -> dict:
        value = doc.get(key, {})
        if key not in doc and required:
            self.problem(f"[{key}]", "missing table")
        if not isinstance(value, dict):
            self.problem(f"[{key}]", "must be a table")
            return {}
        return value

    def unknown(self, table: dict, known: tuple[str, ...], where: str) -> None:
        extra = sorted(set(table) - set(known))
        if extra:
            self.problem(where, f"unknown field(s) {extra}; known: {sorted(known)}")

    def file(self, value: Any, where: str, *, required: bool = True, must_exist: bool = True) -> Path | None:
        if value is None:
            if required:
                self.problem(where, "missing; give a file path (relative to the lab config's folder)")
            return None
        if not isinstance(value, str) or not value:
            self.problem(where, f"{value!r} is not a file path")
            return None
        p = Path(value).expanduser()
        p = p if p.is_absolute() else self.base / p
        if must_exist and not p.exists():
            self.problem(where, f"{p} not found")
        return p

    def number(self, table: dict, key: str, default: float, where: str, *, minimum: float = 0.0) -> float:
        value = table.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < minimum:
            self.problem(f"{where} {key}", f"{value!r}: give a number ≥ {minimum}")
            return default
        return float(value)

    def flag(self, table: dict, key: str, default: bool, where: str) -> bool:
        value = table.get(key, default)
        if not isinstance(value, bool):
            self.problem(f"{where} {key}", f"{value!r}: give true or false")
            return default
        return value

    def text(self, table: dict, key: str, default: str, where: str) -> str:
        value = table.get(key, default)
        if not isinstance(value, str):
            self.problem(f"{where} {key}", f"{value!r}: give a string")
            return default
        return value

    # ------------------------------------------------------------------ sections
    def lab(self, doc: dict, session_folder: str | Path | None) -> LabConfig:
        self.unknown(doc, _TOP_LEVEL, "top level")
        session = self.table(doc, "session", required=True)
        self.unknown(
            session,
            ("folder", "subject", "name", "description", "belt_speed", "imu_to_camera_offset"),
            "[session]",
        )
        if session_folder is not None:
            folder = Path(session_folder)
        elif session.get("folder") is None:
            self.problem("[session] folder", "missing; give the session folder to write (or --out)")
            folder = Path("live-session")
        else:
            folder = self.file(session.get("folder"), "[session] folder", must_exist=False) or Path("live-session")
        subject = self.file(session.get("subject"), "[session] subject") or Path("subject.toml")
        belt_speed = session.get("belt_speed")
        if belt_speed is not None:
            belt_speed = self.number(session, "belt_speed", 0.0, "[session]")
        offset = session.get("imu_to_camera_offset")
        if offset is not None:
            if isinstance(offset, bool) or not isinstance(offset, int | float) or not math.isfinite(offset):
                self.problem("[session] imu_to_camera_offset", f"{offset!r}: give seconds, e.g. 0.015")
                offset = None
            else:
                offset = float(offset)

        method = self.table(doc, "method")
        self.unknown(method, ("name", "config", "overrides"), "[method]")
        method_name = self.text(method, "name", "fixed-lag", "[method]")
        if method_name not in ONLINE_METHODS:
            self.problem("[method] name", f"{method_name!r} has no online form; choose one of {list(ONLINE_METHODS)}")
        method_config = self.file(method.get("config"), "[method] config", required=False)
        overrides = method.get("overrides", {})
        if not isinstance(overrides, dict):
            self.problem("[method] overrides", "must be a table, e.g. overrides = { online.lag_s = 1.0 }")
            overrides = {}

        lsl = self.table(doc, "lsl")
        self.unknown(lsl, ("api_config", "clock_sync", "resolve_timeout_s", "outlet_name"), "[lsl]")
        api_config = self.file(lsl.get("api_config"), "[lsl] api_config", required=False)
        resolve_timeout = self.number(lsl, "resolve_timeout_s", 30.0, "[lsl]")
        outlet_name = self.text(lsl, "outlet_name", "gaitsam", "[lsl]")

        imu = self.imu_streams(self.table(doc, "imu", required=True))
        cameras = self.cameras(self.table(doc, "cameras"))
        lab = LabConfig(
            path=self.path,
            session_folder=folder,
            subject=subject,
            imu=imu,
            cameras=cameras,
            method=method_name,
            method_config=method_config,
            method_overrides=dict(overrides),
            name=self.text(session, "name", folder.name, "[session]"),
            description=self.text(session, "description", "", "[session]"),
            belt_speed=belt_speed,
            imu_to_camera_offset=offset,
            lsl_api_config=api_config,
            clock_sync=self.flag(lsl, "clock_sync", True, "[lsl]"),
            resolve_timeout_s=resolve_timeout,
            outlet_name=outlet_name,
            detection=self.detection(self.table(doc, "detection")),
            timing=self.timing(self.table(doc, "timing")),
            display=self.display(self.table(doc, "display")),
        )
        if self.problems:
            raise LabConfigError(self.problems)
        return lab

    def imu_streams(self, table: dict) -> dict[str, ImuStreamConfig]:
        out: dict[str, ImuStreamConfig] = {}
        if not table:
            self.problem("[imu]", "no IMU stream; add one table per unit, e.g. [imu.sacrum] stream = 'imu_sacrum'")
        for unit, entry in table.items():
            where = f"[imu.{unit}]"
            if unit not in UNIT_NAMES:
                self.problem(where, f"unknown unit {unit!r}; units are {list(UNIT_NAMES)}")
                continue
            if not isinstance(entry, dict):
                self.problem(where, "must be a table with at least stream = '<LSL stream name>'")
                continue
            self.unknown(entry, ("stream", "source_id", "acc_units", "gyro_units", "channels"), where)
            stream = self.text(entry, "stream", "", where)
            if not stream and isinstance(entry.get("stream", ""), str):  # a wrong type: text() said so
                self.problem(f"{where} stream", "missing; give the unit's LSL stream name")
            acc_units = self.text(entry, "acc_units", ACC_UNITS, where)
            if acc_units not in ACC_UNIT_SCALE:
                self.problem(f"{where} acc_units", f"{acc_units!r}: use one of {list(ACC_UNIT_SCALE)}")
                acc_units = ACC_UNITS
            gyro_units = self.text(entry, "gyro_units", GYRO_UNITS, where)
            if gyro_units not in GYRO_UNIT_SCALE:
                self.problem(f"{where} gyro_units", f"{gyro_units!r}: use one of {list(GYRO_UNIT_SCALE)}")
                gyro_units = GYRO_UNITS
            channels = entry.get("channels")
            if channels is not None and (
                not isinstance(channels, list)
                or len(channels) != 6
                or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in channels)
            ):
                self.problem(
                    f"{where} channels",
                    f"{channels!r}: give the 6 channel indices of {', '.join(IMU_CHANNEL_LABELS)}, e.g. [0, 1, 2, 3, 4, 5]",
                )
                channels = None
            out[unit] = ImuStreamConfig(
                unit=unit,
                stream=stream,
                source_id=self.text(entry, "source_id", "", where),
                acc_units=acc_units,
                gyro_units=gyro_units,
                channels=channels,
            )
        return out

    def cameras(self, table: dict) -> dict[str, CameraConfig]:
        out: dict[str, CameraConfig] = {}
        for name, entry in table.items():
            where = f"[cameras.{name}]"
            if not isinstance(entry, dict):
                self.problem(where, "must be a table with calibration = '<camera YAML>' and source = <index or file>")
                continue
            if "," in name:
                self.problem(where, "a camera name may not contain commas (it is a markers.csv field)")
            self.unknown(entry, ("calibration", "source", "frame_stream", "latency_s"), where)
            calibration = self.file(entry.get("calibration"), f"{where} calibration")
            source = entry.get("source")
            if isinstance(source, bool) or not isinstance(source, int | str) or source == "":
                self.problem(
                    f"{where} source", f"{source!r}: give a USB camera index (0, 1, ...), a video file or a URL"
                )
                source = 0
            elif isinstance(source, str) and "://" not in source:
                resolved = self.file(source, f"{where} source")
                source = str(resolved) if resolved is not None else source
            out[name] = CameraConfig(
                name=name,
                calibration=calibration or Path(f"{name}.yml"),
                source=source,
                frame_stream=self.text(entry, "frame_stream", "", where),
                latency_s=self.number(entry, "latency_s", 0.0, where),
            )
        return out

    def detection(self, table: dict) -> DetectionConfig:
        where = "[detection]"
        self.unknown(table, tuple(f.name for f in _fields(DetectionConfig)), where)
        default = DetectionConfig()
        refinement = self.text(table, "corner_refinement", default.corner_refinement, where)
        from gaitsam.vision.detect import CORNER_REFINEMENTS

        if refinement not in CORNER_REFINEMENTS:
            self.problem(f"{where} corner_refinement", f"{refinement!r}: use one of {list(CORNER_REFINEMENTS)}")
            refinement = default.corner_refinement
        return DetectionConfig(
            dictionary=self.text(table, "dictionary", default.dictionary, where),
            roi_tracking=self.flag(table, "roi_tracking", default.roi_tracking, where),
            downscale=self.number(table, "downscale", default.downscale, where, minimum=1.0),
            corner_refinement=refinement,
            processes=self.flag(table, "processes", default.processes, where),
            nice=self.niceness(table, default.nice, where),
        )

    def niceness(self, table: dict, default: int, where: str) -> int:
        value = table.get("nice", default)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 19:
            self.problem(f"{where} nice", f"{value!r}: give a whole number from 0 (no change) to 19")
            return default
        return value

    def timing(self, table: dict) -> TimingConfig:
        where = "[timing]"
        names = tuple(f.name for f in _fields(TimingConfig))
        self.unknown(table, names, where)
        default = TimingConfig()
        return TimingConfig(**{n: self.number(table, n, getattr(default, n), where) for n in names})

    def display(self, table: dict) -> DisplayConfig:
        where = "[display]"
        self.unknown(table, tuple(f.name for f in _fields(DisplayConfig)), where)
        d = DisplayConfig()
        port = table.get("view_port", d.view_port)
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port < 65536:
            self.problem(f"{where} view_port", f"{port!r}: give a TCP port (0 picks a free one)")
            port = d.view_port
        return DisplayConfig(
            print_interval_s=self.number(table, "print_interval_s", d.print_interval_s, where),
            view=self.flag(table, "view", d.view, where),
            view_address=self.text(table, "view_address", d.view_address, where),
            view_port=port,
            view_history_s=self.number(table, "view_history_s", d.view_history_s, where, minimum=0.5),
            view_rate_hz=self.number(table, "view_rate_hz", d.view_rate_hz, where, minimum=1.0),
        )


def _fields(cls):
    from dataclasses import fields

    return fields(cls)


# ============================================================================ the session header
def load_cameras(lab: LabConfig):
    """Each camera's calibration (:class:`gaitsam.vision.camera.Camera`, named as in the lab config).

    Raises
    ------
    LabConfigError
        For a calibration without its pose in R0 (``gaitsam world-frame`` adds it).
    """
    from gaitsam.vision.camera import Camera
    from gaitsam.vision.dictionary import VisionError

    cameras = {}
    problems = []
    for name, cam in lab.cameras.items():
        try:
            camera = Camera.load(cam.calibration, name=name)
        except VisionError as e:
            problems.append(f"{lab.path}: [cameras.{name}] calibration: {e}")
            continue
        if camera.w_T_camera is None:
            problems.append(
                f"{lab.path}: [cameras.{name}] calibration: {cam.calibration} has no pose in R0 (w_T_camera); "
                "run `gaitsam world-frame --camera ...` on a view of the floor marker first"
            )
        cameras[name] = camera
    if problems:
        raise LabConfigError(problems)
    return cameras


def session_header(lab: LabConfig, cameras: dict, *, metadata: dict | None = None):
    """The live session before any measurement: subject, units, cameras, clock offset, empty streams.

    It is what the online estimator is built from (a live run has no complete session)
    and what the session recorder writes ``session.toml`` from.
    """
    import numpy as np

    from gaitsam.session import ImuStream, MarkerObservations, Session
    from gaitsam.subject import Subject, SubjectError

    try:
        subject = Subject.load(lab.subject)
    except SubjectError as e:
        raise LabConfigError(f"{lab.path}: [session] subject: {e}") from None
    missing = [u for u in lab.imu if u not in subject.units]
    if missing:
        raise LabConfigError(
            f"{lab.path}: [imu] units {missing} have no placement in {lab.subject}; calibrate them "
            "(`gaitsam calibrate subject`) or remove their [imu.<unit>] tables"
        )
    units = [u for u in UNIT_NAMES if u in lab.imu]
    return Session(
        imu={u: ImuStream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))) for u in units},
        markers=MarkerObservations.empty(),
        subject=subject,
        metadata={"name": lab.name, "description": lab.description, **(metadata or {})},
        belt_speed=lab.belt_speed,
        cameras={name: camera.w_T_camera for name, camera in cameras.items()},
        imu_to_camera_offset=lab.imu_to_camera_offset,
    )
