"""A session folder from real recordings: raw IMU logs, camera videos and the calibration files.

The lab records one IMU log per unit (any CSV: a column mapping in TOML says which
column is what, and in which units), one video per camera, and has run the
calibrations (``gaitsam camera-calibrate`` and ``world-frame`` per camera,
``gaitsam calibrate imu`` / ``unit`` per unit, ``gaitsam calibrate subject`` per
subject).  An *import recipe* names them all; :func:`import_session` turns them into
a validated :class:`~gaitsam.session.Session`:

- each IMU log is read through its mapping, converted to s, m/s², rad/s, corrected by
  the unit's IMU intrinsics when given, and put on the camera clock by adding that
  unit's ``imu_to_camera_offset_s`` from its unit calibration (each unit may have its
  own clock); the session then records ``[clock] imu_to_camera_offset = 0``;
- the unit calibrations' IMU rotation and side-marker transforms replace those of the
  subject file;
- the bracelet markers are detected in the videos (:func:`gaitsam.vision.fusion.detect_videos`),
  the camera poses come from the camera files.

Every input problem is reported at once, each naming the file, the line or field and
the fix.  The formats are in ``docs/file-formats.md``.
"""

from __future__ import annotations

import csv
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam.conventions import DEG2RAD, GRAVITY_MAGNITUDE, UNIT_NAMES, pose_from_position_quat

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
ACC_UNITS = {"m/s^2": 1.0, "g": GRAVITY_MAGNITUDE}
GYRO_UNITS = {"rad/s": 1.0, "deg/s": DEG2RAD}
IMU_FIELDS = ("t", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")


class RecordingError(ValueError):
    """Recordings that cannot make a session; ``problems`` lists each, with file, line or field and fix."""

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


@dataclass
class ColumnMapping:
    """How to read one raw IMU log: delimiter, header position, column names and units.

    Attributes
    ----------
    columns : dict
        gaitsam field (``t``, ``acc_x`` … ``gyro_z``) → the log's column name.
    time_unit, acc_unit, gyro_unit : str
        ``s``/``ms``/``us``/``ns``; ``m/s^2``/``g``; ``rad/s``/``deg/s``.
    delimiter : str
        ``,``, ``;`` or a tab.
    skip_lines : int
        Lines before the header line (a logger's preamble).
    source : str
        The mapping file, for messages.
    """

    columns: dict[str, str]
    time_unit: str = "s"
    acc_unit: str = "m/s^2"
    gyro_unit: str = "rad/s"
    delimiter: str = ","
    skip_lines: int = 0
    source: str = "column mapping"

    @classmethod
    def load(cls, path: str | Path) -> ColumnMapping:
        path = Path(path)
        doc = _read_toml(path, "column mapping")
        problems = []
        columns = doc.get("columns")
        if not isinstance(columns, dict):
            raise RecordingError(f"{path}: no [columns] table; it maps {list(IMU_FIELDS)} to the log's column names")
        missing = [f for f in IMU_FIELDS if f not in columns]
        if missing:
            problems.append(f"{path}: [columns] lacks {missing}; every field needs the log's column name")
        unknown = sorted(set(columns) - set(IMU_FIELDS))
        if unknown:
            problems.append(f"{path}: [columns] has unknown field(s) {unknown}; fields are {list(IMU_FIELDS)}")
        units = doc.get("units", {})
        choices = {"t": TIME_UNITS, "acc": ACC_UNITS, "gyro": GYRO_UNITS}
        for key, allowed in choices.items():
            if key in units and units[key] not in allowed:
                problems.append(f"{path}: units.{key} = {units[key]!r}; use one of {sorted(allowed)}")
        delimiter = doc.get("delimiter", ",")
        if delimiter not in (",", ";", "\t"):
            problems.append(f"{path}: delimiter = {delimiter!r}; use ',', ';' or '\\t'")
        if problems:
            raise RecordingError(problems)
        return cls(
            columns={k: str(v) for k, v in columns.items()},
            time_unit=units.get("t", "s"),
            acc_unit=units.get("acc", "m/s^2"),
            gyro_unit=units.get("gyro", "rad/s"),
            delimiter=delimiter,
            skip_lines=int(doc.get("skip_lines", 0)),
            source=str(path),
        )


def read_imu_log(path: str | Path, mapping: ColumnMapping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``t`` (s), ``acc`` (m/s²) and ``gyro`` (rad/s) of a raw log, read through ``mapping``.

    Raises :class:`RecordingError` listing the missing columns, non-numeric fields (with
    their lines) and times that do not increase.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise RecordingError(f"{path}: IMU log not found") from None
    header_line = mapping.skip_lines
    if len(lines) <= header_line + 1:
        raise RecordingError(
            f"{path}: no data after the header (line {header_line + 1}); check skip_lines in {mapping.source}"
        )
    reader = csv.reader(lines[header_line:], delimiter=mapping.delimiter)
    header = [h.strip() for h in next(reader)]
    missing = [f"{f} = {c!r}" for f, c in mapping.columns.items() if c not in header]
    if missing:
        raise RecordingError(
            f"{path}: line {header_line + 1}: no column for {', '.join(missing)} (the header has {header}); "
            f"fix [columns] in {mapping.source}"
        )
    index = {f: header.index(c) for f, c in mapping.columns.items()}
    values = np.full((len(lines) - header_line - 1, len(IMU_FIELDS)), np.nan)
    bad: list[int] = []
    n = 0
    for k, row in enumerate(reader, start=header_line + 2):
        if not row or not any(x.strip() for x in row):
            continue
        try:
            values[n] = [float(row[index[f]]) for f in IMU_FIELDS]
        except (ValueError, IndexError):
            bad.append(k)
            continue
        n += 1
    if bad:
        shown = ", ".join(map(str, bad[:5])) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise RecordingError(f"{path}: line(s) {shown}: a mapped field is missing or not a number")
    values = values[:n]
    t = values[:, 0] * TIME_UNITS[mapping.time_unit]
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise RecordingError(
            f"{path}: data row {int(back[0]) + 2} (time {t[back[0] + 1]!r} s): time does not increase; "
            "sort the log by time and drop duplicated samples"
        )
    acc = values[:, 1:4] * ACC_UNITS[mapping.acc_unit]
    gyro = values[:, 4:7] * GYRO_UNITS[mapping.gyro_unit]
    return t, acc, gyro


def read_imu_intrinsics(path: str | Path):
    """The (accelerometer, gyroscope) models a ``gaitsam calibrate imu`` TOML holds."""
    from gaitsam.calibration.imu_intrinsics import AccelerometerModel, GyroscopeModel

    path = Path(path)
    doc = _read_toml(path, "IMU calibration")
    try:
        a, g = doc["accelerometer"], doc["gyroscope"]
        acc = AccelerometerModel(
            misalignment=np.array([a["misalignment_rad"][k] for k in ("yz", "zy", "zx")], dtype=float),
            scale=np.asarray(a["scale"], dtype=float),
            bias=np.asarray(a["bias"], dtype=float),
        )
        gyro = GyroscopeModel(
            misalignment=np.array(
                [g["misalignment_rad"][k] for k in ("yz", "zy", "xz", "zx", "xy", "yx")], dtype=float
            ),
            scale=np.asarray(g["scale"], dtype=float),
            bias=np.asarray(g["bias"], dtype=float),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(
            f"{path}: not an IMU calibration written by `gaitsam calibrate imu` (missing {e})"
        ) from None
    return acc, gyro


@dataclass
class UnitCalibration:
    """What ``gaitsam calibrate unit`` found for one unit."""

    unit: str
    imu_to_camera_offset_s: float
    unit_T_imu: np.ndarray
    unit_T_left: np.ndarray
    unit_T_right: np.ndarray

    @classmethod
    def load(cls, path: str | Path) -> UnitCalibration:
        path = Path(path)
        doc = _read_toml(path, "unit calibration")

        def pose(key: str) -> np.ndarray:
            table = doc[key]
            return pose_from_position_quat(np.asarray(table["position"], float), np.asarray(table["quaternion"], float))

        try:
            return cls(
                unit=str(doc["unit"]),
                imu_to_camera_offset_s=float(doc["imu_to_camera_offset_s"]),
                unit_T_imu=pose("unit_T_imu"),
                unit_T_left=pose("unit_T_left"),
                unit_T_right=pose("unit_T_right"),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise RecordingError(
                f"{path}: not a unit calibration written by `gaitsam calibrate unit` (missing {e})"
            ) from None


@dataclass
class ImportRecipe:
    """An import recipe (TOML), its paths resolved against the recipe's folder."""

    source: Path
    name: str
    description: str
    belt_speed: float | None
    subject: Path
    imu_files: dict[str, Path]
    imu_mappings: dict[str, Path]
    imu_calibrations: dict[str, Path]
    unit_calibrations: dict[str, Path]
    videos: list[Path]
    camera_files: list[Path]
    bracelets: Path | None
    timestamps: list[Path] | None = None
    notes: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, path: str | Path) -> ImportRecipe:
        path = Path(path)
        doc = _read_toml(path, "import recipe")
        root = path.parent
        problems: list[str] = []

        def file(value: Any, where: str) -> Path:
            p = root / str(value)
            if not p.exists():
                problems.append(f"{path}: {where} = {value!r}: {p} not found")
            return p

        session = doc.get("session", {})
        imu = doc.get("imu", {})
        files = imu.get("files", {})
        if not isinstance(files, dict) or not files:
            problems.append(f'{path}: no [imu.files] table; give one raw log per unit, e.g. sacrum = "raw/sacrum.csv"')
            files = {}
        unknown = sorted(set(files) - set(UNIT_NAMES))
        if unknown:
            problems.append(f"{path}: [imu.files] has unknown unit(s) {unknown}; units are {list(UNIT_NAMES)}")
        mapping = imu.get("columns")
        per_unit = imu.get("unit_columns", {})
        mappings = {}
        for unit in files:
            value = per_unit.get(unit, mapping)
            if value is None:
                problems.append(f"{path}: imu.columns: no column mapping for {unit}; name a mapping TOML")
            else:
                mappings[unit] = file(value, f"imu.columns ({unit})")
        if "subject" not in session:
            problems.append(f'{path}: [session] lacks subject = "subject.toml" (from `gaitsam calibrate subject`)')
        units = doc.get("units", {})
        cameras = doc.get("cameras", {})
        videos = [file(v, "cameras.videos") for v in cameras.get("videos", [])]
        camera_files = [file(v, "cameras.calibrations") for v in cameras.get("calibrations", [])]
        if len(videos) != len(camera_files):
            problems.append(
                f"{path}: {len(videos)} cameras.videos but {len(camera_files)} cameras.calibrations; one file per video"
            )
        if not videos:
            problems.append(f"{path}: [cameras] lists no videos; give videos = [...] and calibrations = [...]")
        timestamps = cameras.get("timestamps")
        recipe = cls(
            source=path,
            name=str(session.get("name", "")),
            description=str(session.get("description", "")),
            belt_speed=float(session["belt_speed"]) if "belt_speed" in session else None,
            subject=file(session.get("subject", "subject.toml"), "session.subject"),
            imu_files={u: file(v, f"imu.files.{u}") for u, v in files.items()},
            imu_mappings=mappings,
            imu_calibrations={u: file(v, f"imu.calibration.{u}") for u, v in imu.get("calibration", {}).items()},
            unit_calibrations={u: file(v, f"units.{u}") for u, v in units.items()},
            videos=videos,
            camera_files=camera_files,
            bracelets=file(cameras["bracelets"], "cameras.bracelets") if "bracelets" in cameras else None,
            timestamps=[file(v, "cameras.timestamps") for v in timestamps] if timestamps else None,
        )
        if recipe.bracelets is None:
            recipe.notes.append("no cameras.bracelets: the marker ids come from the subject's units")
        missing_units = [u for u in files if u not in recipe.unit_calibrations]
        if missing_units:
            recipe.notes.append(
                f"no unit calibration for {missing_units}: their IMU clocks are taken as the camera clock and "
                "their bracelet geometry from the subject file"
            )
        if problems:
            raise RecordingError(problems)
        return recipe


def _read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise RecordingError(f"{path}: the {what} is not valid TOML ({e})") from None


@dataclass
class ImportReport:
    """What :func:`import_session` did, for the user."""

    clock_offsets_s: dict[str, float] = field(default_factory=dict)
    videos: list[Any] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def import_session(recipe: ImportRecipe, *, progress: bool | None = None) -> tuple[Any, ImportReport]:
    """Build (and validate) the session a recipe describes; nothing is written.

    Returns the :class:`~gaitsam.session.Session` and an :class:`ImportReport`.  Save it
    with ``session.save(folder)``.
    """
    from gaitsam.session import ImuStream, Session
    from gaitsam.subject import Subject, SubjectError
    from gaitsam.vision import VisionError
    from gaitsam.vision.camera import Camera
    from gaitsam.vision.detect import BraceletMap
    from gaitsam.vision.fusion import detect_videos

    report = ImportReport(notes=list(recipe.notes))
    problems: list[str] = []
    try:
        subject = Subject.load(recipe.subject)
    except SubjectError as e:
        raise RecordingError(str(e)) from None
    for unit, path in recipe.unit_calibrations.items():
        cal = UnitCalibration.load(path)
        if cal.unit != unit:
            problems.append(f"{path}: is the calibration of unit {cal.unit!r}, listed for {unit!r} in {recipe.source}")
            continue
        if unit not in subject.units:
            problems.append(f"{recipe.subject}: has no unit {unit!r}, which {path} calibrates")
            continue
        placement = subject.units[unit]
        placement.unit_T_imu, placement.unit_T_left, placement.unit_T_right = (
            cal.unit_T_imu,
            cal.unit_T_left,
            cal.unit_T_right,
        )
        report.clock_offsets_s[unit] = cal.imu_to_camera_offset_s

    imu: dict[str, ImuStream] = {}
    for unit in UNIT_NAMES:
        if unit not in recipe.imu_files:
            continue
        try:
            mapping = ColumnMapping.load(recipe.imu_mappings[unit])
            t, acc, gyro = read_imu_log(recipe.imu_files[unit], mapping)
            if unit in recipe.imu_calibrations:
                acc_model, gyro_model = read_imu_intrinsics(recipe.imu_calibrations[unit])
                acc, gyro = acc_model.apply(acc), gyro_model.apply(gyro)
        except RecordingError as e:
            problems += e.problems
            continue
        # Each unit's own clock onto the camera clock (paper Sec. II.B: the unit calibration's offset).
        imu[unit] = ImuStream(t + report.clock_offsets_s.get(unit, 0.0), acc, gyro)
    if problems:
        raise RecordingError(problems)

    try:
        cameras = [Camera.load(p) for p in recipe.camera_files]
        bracelets = BraceletMap.load(recipe.bracelets) if recipe.bracelets else BraceletMap.from_subject(subject)
    except (VisionError, ValueError, OSError) as e:
        raise RecordingError(str(e)) from None
    unposed = [str(p) for p, c in zip(recipe.camera_files, cameras) if c.w_T_camera is None]
    if unposed:
        report.notes.append(f"cameras without a world pose (run `gaitsam world-frame`): {', '.join(unposed)}")
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        for camera, path in zip(cameras, recipe.camera_files):
            camera.name = Path(path).stem
    fusion, report.videos = detect_videos(
        [str(v) for v in recipe.videos],
        cameras,
        bracelets,
        timestamps=[str(p) for p in recipe.timestamps] if recipe.timestamps else None,
        progress=progress,
    )
    if not fusion.rows_:
        raise RecordingError(
            f"no bracelet marker was detected in {[str(v) for v in recipe.videos]}; check the bracelet ids and "
            "dictionary, and that the camera files belong to these videos"
        )
    markers = fusion.to_observations()
    t_cam = (float(markers.t.min()), float(markers.t.max()))
    for unit, stream in imu.items():
        overlap = min(stream.t[-1], t_cam[1]) - max(stream.t[0], t_cam[0])
        if overlap <= 0:
            problems.append(
                f"{recipe.imu_files[unit]}: after the clock offset its samples ({stream.t[0]:.2f}–{stream.t[-1]:.2f} s) "
                f"do not overlap the cameras' ({t_cam[0]:.2f}–{t_cam[1]:.2f} s); check the time unit in its column "
                "mapping and the unit calibration's imu_to_camera_offset_s"
            )
    if problems:
        raise RecordingError(problems)
    metadata = {
        "name": recipe.name or recipe.source.parent.name,
        "description": recipe.description,
        "imported_from": str(recipe.source),
        "imu_clock_offsets_applied_s": {u: float(v) for u, v in report.clock_offsets_s.items()},
    }
    session = Session(
        imu=imu,
        markers=markers,
        subject=subject,
        metadata=metadata,
        belt_speed=recipe.belt_speed,
        cameras={c.name: c.w_T_camera for c in cameras},
        imu_to_camera_offset=0.0,
    )
    found = session.validate()
    if found:
        raise RecordingError(found)
    return session, report
