"""Simulator configuration: one :class:`SimConfig`, read from a TOML preset.

The presets ``ideal``, ``paper2021`` and ``hard`` ship as package data
(``gaitsam/presets/*.toml``); copy one and edit it.  Every TOML table maps to one
dataclass below and every key to one of its fields; an unknown table or key, or a
value of the wrong type, is a :class:`SimConfigError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from gaitsam.conventions import GAIT2392_PELVIS_TO_ISB_TILT_DEG
from gaitsam.sim.anthropometry import AnthropometryConfig, CalibrationErrorConfig
from gaitsam.sim.calibration_recordings import CalibrationProtocolConfig
from gaitsam.sim.cameras import CameraConfig, MarkerObservationConfig, default_cameras
from gaitsam.sim.imu import ImuConfig, SensorErrorConfig
from gaitsam.sim.motion import VariabilityConfig
from gaitsam.sim.sta import StaConfig

PRESETS: tuple[str, ...] = ("ideal", "paper2021", "hard")
PRESET_DIR = Path(__file__).resolve().parents[1] / "presets"
"""The packaged presets (``gaitsam/presets``, shipped as package data)."""


class SimConfigError(ValueError):
    """A simulator configuration that cannot be used; the message names the file and key."""


@dataclass
class MotionConfig:
    """Where the true motion comes from.

    Attributes
    ----------
    source : str
        ``"gait2392"`` (the OpenSim trial), ``"fukuchi"`` (a Fukuchi 2018 treadmill
        subject), a Fukuchi file name, or a path to a user's ``.mot`` or cycle table.
    stride_time : float
        Mean stride time (s); 0 keeps the source's (a cycle table has none: 1.1 s).
    left_phase : float
        Where the left cycle starts in the right one (cycle tables only; 0.5 = half).
    pelvis_tilt_offset_deg : float
        Anterior pelvis re-tilt of a ``.mot`` source (deg; femurs kept in place, see
        :func:`gaitsam.sim.motion.retilt_pelvis`).  2.45° is the Gait2392-to-ISB pelvis
        convention (:data:`gaitsam.conventions.GAIT2392_PELVIS_TO_ISB_TILT_DEG`); more
        is a change of the subject's posture.  Cycle tables ignore it.
    """

    source: str = "gait2392"
    stride_time: float = 0.0
    left_phase: float = 0.5
    pelvis_tilt_offset_deg: float = GAIT2392_PELVIS_TO_ISB_TILT_DEG


@dataclass
class ClockConfig:
    """Camera clock against the IMU clock.

    Attributes
    ----------
    imu_to_camera_offset : float
        True offset (s) at t = 0: camera time = IMU time · (1 + drift) + offset.
    drift_ppm : float
        Rate difference of the two crystal clocks (parts per million; typical
        oscillators differ by 10–100 ppm, i.e. 0.6–6 ms per minute).
    report_offset : bool
        Write the offset into the session, as a time-offset calibration would.
    offset_calibration_std : float
        Error of that reported offset (s).
    """

    imu_to_camera_offset: float = 0.0
    drift_ppm: float = 0.0
    report_offset: bool = True
    offset_calibration_std: float = 0.0


@dataclass
class SimConfig:
    """Everything that defines a simulated session (see the module docstrings of
    :mod:`gaitsam.sim.motion`, ``anthropometry``, ``sta``, ``imu``, ``cameras`` and
    ``calibration_recordings``)."""

    name: str = "custom"
    description: str = ""
    motion: MotionConfig = field(default_factory=MotionConfig)
    variability: VariabilityConfig = field(default_factory=VariabilityConfig)
    anthropometry: AnthropometryConfig = field(default_factory=AnthropometryConfig)
    calibration: CalibrationErrorConfig = field(default_factory=CalibrationErrorConfig)
    calibration_protocol: CalibrationProtocolConfig = field(default_factory=CalibrationProtocolConfig)
    sta: StaConfig = field(default_factory=StaConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    markers: MarkerObservationConfig = field(default_factory=MarkerObservationConfig)
    cameras: list[CameraConfig] = field(default_factory=default_cameras)
    clock: ClockConfig = field(default_factory=ClockConfig)

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> SimConfig:
        return _build(cls, d, source, "")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _resolve_type(tp):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _resolve_type(args[0])
    return tp


def _build(cls, d, source: str, where: str):
    if not isinstance(d, dict):
        raise SimConfigError(f"{source}: [{where.rstrip('.')}] must be a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise SimConfigError(
            f"{source}: unknown key(s) {', '.join(where + k for k in unknown)}; "
            f"[{where.rstrip('.') or 'top level'}] accepts {', '.join(sorted(names))}"
        )
    kwargs = {}
    for key, value in d.items():
        tp = _resolve_type(hints[key])
        kwargs[key] = _convert(tp, value, source, where + key)
    return cls(**kwargs)


def _convert(tp, value, source: str, key: str):
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, source, key + ".")
    origin = typing.get_origin(tp)
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise SimConfigError(f"{source}: {key} must be a list")
        return [_convert(_resolve_type(item), v, source, f"{key}[{i}]") for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SimConfigError(f"{source}: {key} = {value!r} must be a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SimConfigError(f"{source}: {key} = {value!r} must be a whole number")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise SimConfigError(f"{source}: {key} = {value!r} must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise SimConfigError(f"{source}: {key} = {value!r} must be a string")
        return value
    return value


def _check(config: SimConfig, source: str) -> SimConfig:
    """Range checks that the types cannot express."""

    def positive(key: str, value: float) -> None:
        if not value > 0:
            raise SimConfigError(f"{source}: {key} = {value!r} must be > 0")

    def non_negative(key: str, value: float) -> None:
        if value < 0:
            raise SimConfigError(f"{source}: {key} = {value!r} must be ≥ 0")

    def probability(key: str, value: float) -> None:
        if not 0.0 <= value <= 1.0:
            raise SimConfigError(f"{source}: {key} = {value!r} must be a probability in [0, 1]")

    positive("imu.rate_hz", config.imu.rate_hz)
    if config.imu.stream not in ("calibrated", "raw"):
        raise SimConfigError(f"{source}: imu.stream = {config.imu.stream!r} must be 'calibrated' or 'raw'")
    positive("anthropometry.height", config.anthropometry.height)
    if config.anthropometry.hjc_method not in ("harrington", "bell"):
        raise SimConfigError(f"{source}: anthropometry.hjc_method must be 'harrington' or 'bell'")
    for sensor in ("accelerometer", "gyroscope"):
        s: SensorErrorConfig = getattr(config.imu, sensor)
        for f in dataclasses.fields(s):
            non_negative(f"imu.{sensor}.{f.name}", getattr(s, f.name))
    for f in dataclasses.fields(config.markers):
        value = getattr(config.markers, f.name)
        if f.name.endswith("probability"):
            probability(f"markers.{f.name}", value)
        else:
            non_negative(f"markers.{f.name}", value)
    if not config.cameras:
        raise SimConfigError(f"{source}: [[cameras]] is empty; a session needs at least one camera")
    names = [c.name for c in config.cameras]
    if len(set(names)) != len(names):
        raise SimConfigError(f"{source}: camera names {names} repeat; give each [[cameras]] its own name")
    for i, c in enumerate(config.cameras):
        positive(f"cameras[{i}].rate_hz", c.rate_hz)
        positive(f"cameras[{i}].focal_px", c.focal_px)
        if len(c.position) != 3 or len(c.look_at) != 3 or len(c.image_size) != 2:
            raise SimConfigError(
                f"{source}: cameras[{i}] needs position [x, y, z], look_at [x, y, z], image_size [w, h]"
            )
    non_negative("motion.stride_time", config.motion.stride_time)
    return config


def load_config(path: str | Path) -> SimConfig:
    """Read a simulator TOML file."""
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SimConfigError(f"{path}: simulator preset not found; presets are {', '.join(PRESETS)}") from None
    except tomllib.TOMLDecodeError as e:
        raise SimConfigError(f"{path}: not valid TOML ({e})") from None
    return _check(SimConfig.from_dict(d, str(path)), str(path))


def preset_path(name: str) -> Path:
    """The packaged TOML of a preset."""
    if name not in PRESETS:
        raise SimConfigError(f"unknown preset {name!r}; presets are {', '.join(PRESETS)}, or give a TOML path")
    return PRESET_DIR / f"{name}.toml"


def load_preset(preset: str | Path | SimConfig) -> SimConfig:
    """A :class:`SimConfig` from a preset name, a TOML path, or a config (returned as is)."""
    if isinstance(preset, SimConfig):
        return _check(preset, "SimConfig")
    if isinstance(preset, str) and preset in PRESETS:
        return load_config(preset_path(preset))
    return load_config(Path(preset))
