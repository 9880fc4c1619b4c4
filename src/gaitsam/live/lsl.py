"""Lab Streaming Layer: the IMU inlets, the estimate outlets and the replay's outlets.

Every stream is timestamped on the LSL clock (``pylsl.local_clock()``, seconds of a
monotonic clock); inlets apply LSL's clock synchronisation, so streams from other
computers arrive on this computer's clock.  A live session's times are LSL times minus
the session's origin ``lsl_t0`` (recorded in ``session.toml``).

liblsl reads its configuration (``lsl_api.cfg``) once, when the library is first
used; :func:`configure` points it at a file before that.  :func:`write_loopback_config`
writes one that keeps every stream on this computer (stream discovery on 127.0.0.1
only, in a private LSL session id), for replays and tests.

Streams
-------
IMU (one per unit)
    6 channels ``acc_x, acc_y, acc_z, gyro_x, gyro_y, gyro_z`` (labels in the stream's
    ``desc/channels``), float32 or float64, the unit's nominal rate.
Frame triggers (``gaitsam replay``, one per camera)
    1 int32 channel, the frame number in the camera's video; the timestamp is the
    frame's capture time.  Type ``VideoFrames``.
Estimates (``gaitsam live``)
    36 float64 channels: the 18 coordinates (degrees, metres for the pelvis
    translations; OpenSim signs, as in ``.mot`` files), then their standard
    deviations (NaN when the estimator gives none); the timestamp is the capture time
    of the frame estimated.  ``<outlet>_coordinates`` carries the filtered estimates
    at once, ``<outlet>_coordinates_smoothed`` the fixed-lag smoothed ones, later.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np

from gaitsam.conventions import COORDINATE_NAMES, coordinates_from_degrees, coordinates_to_degrees, is_angular
from gaitsam.io.atomic import atomic_write_text
from gaitsam.live.config import IMU_CHANNEL_LABELS, ImuStreamConfig

ESTIMATE_STREAM_TYPE = "Kinematics"
IMU_STREAM_TYPE = "IMU"
FRAME_STREAM_TYPE = "VideoFrames"


class LslError(RuntimeError):
    """LSL could not start, or a stream could not be found or opened."""


def configure(api_config: str | Path | None) -> None:
    """Point liblsl at ``api_config`` (``LSLAPICFG``) before it is first used in this process.

    Child processes inherit it.  A call after pylsl was imported with another file
    warns: liblsl keeps the configuration it read first.
    """
    if api_config is None:
        return
    path = str(Path(api_config).resolve())
    if "pylsl" in sys.modules and os.environ.get("LSLAPICFG") != path:
        warnings.warn(
            f"pylsl was already imported; liblsl keeps its first configuration, not {path}",
            RuntimeWarning,
            stacklevel=2,
        )
    os.environ["LSLAPICFG"] = path


_LOOPBACK_PEERS = "KnownPeers = {127.0.0.1}"


def write_loopback_config(path: str | Path, session_id: str) -> Path:
    """An ``lsl_api.cfg`` that keeps every stream on this computer.

    Discovery is multicast on the machine scope plus unicast to 127.0.0.1, IPv4 only,
    and streams are visible only to programs using the same ``session_id`` (two
    replays on one computer do not see each other).  liblsl logs errors only.  An
    existing file is replaced only if it is such a config with a ``gaitsam-`` session id
    (gaitsam's own); anything else is an :class:`LslError`.
    """
    text = (
        "[ports]\nIPv6 = disable\n\n"
        "[multicast]\nResolveScope = machine\n\n"
        f"[lab]\n{_LOOPBACK_PEERS}\nSessionID = {session_id}\n\n"
        "[log]\nlevel = -2\n"
    )
    path = Path(path)
    if path.exists() and not _is_loopback_config(path):
        raise LslError(
            f"{path}: exists and is not a loopback lsl_api.cfg that gaitsam wrote; gaitsam replaces only its own "
            "files: move it, or name the lab config differently"
        )
    return atomic_write_text(path, text)


def _is_loopback_config(path: Path) -> bool:
    """Whether ``path`` is a file :func:`write_loopback_config` wrote (its session ids start with gaitsam-)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return False
    return _LOOPBACK_PEERS in text and "SessionID = gaitsam-" in text


def pylsl():
    """The pylsl module; an :class:`LslError` with the fix when liblsl cannot load."""
    try:
        import pylsl as module
    except (ImportError, OSError, RuntimeError) as e:
        raise LslError(f"pylsl / liblsl cannot be loaded ({e}); `pip install pylsl` (its wheel ships liblsl)") from None
    return module


def lost_error() -> type[Exception]:
    """The exception an inlet raises when its stream is gone for good."""
    from pylsl.util import LostError

    return LostError


def local_clock() -> float:
    """The LSL clock (s)."""
    return pylsl().local_clock()


def resolve(name: str, *, source_id: str = "", timeout: float = 30.0):
    """The ``StreamInfo`` of the stream called ``name`` (and ``source_id``, when given).

    Raises
    ------
    LslError
        When no such stream appears within ``timeout`` seconds, naming it and the fix.
    """
    lsl = pylsl()
    predicate = f"name='{name}'" + (f" and source_id='{source_id}'" if source_id else "")
    found = lsl.resolve_bypred(predicate, 1, timeout)
    if not found:
        raise LslError(
            f"no LSL stream {name!r}{f' from source {source_id!r}' if source_id else ''} appeared within "
            f"{timeout:g} s; start the device's LSL app (or `gaitsam replay`), check the stream name in the lab "
            "config, and that both use the same lsl_api.cfg"
        )
    return found[0]


def _flags(clock_sync: bool) -> int:
    """Inlet processing: LSL's clock synchronisation (streams from other computers), or none.

    On one computer the streams already share the clock, and the synchronisation only
    adds its estimate's jitter (tens of microseconds) to every timestamp.
    """
    return pylsl().proc_clocksync if clock_sync else 0


def channel_labels(info) -> list[str]:
    """The ``desc/channels/channel/label`` values of a stream (empty when absent)."""
    labels = []
    channel = info.desc().child("channels").child("channel")
    while not channel.empty():
        labels.append(channel.child_value("label"))
        channel = channel.next_sibling()
    return labels


def _describe_channels(info, labels, units) -> None:
    channels = info.desc().append_child("channels")
    for label, unit in zip(labels, units, strict=True):
        ch = channels.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("unit", unit)


# ============================================================================ IMU
class ImuInlet:
    """One unit's IMU stream: samples in SI, timestamps on this computer's LSL clock.

    Parameters
    ----------
    config : ImuStreamConfig
    timeout : float
        Seconds to wait for the stream to appear.
    """

    def __init__(self, config: ImuStreamConfig, *, timeout: float = 30.0, clock_sync: bool = True) -> None:
        lsl = pylsl()
        self.config = config
        self.info = resolve(config.stream, source_id=config.source_id, timeout=timeout)
        self.nominal_rate = float(self.info.nominal_srate()) or None
        self.source_id = self.info.source_id()
        n = self.info.channel_count()
        self.channels = self._channel_indices(n)
        self.inlet = lsl.StreamInlet(
            self.info, max_buflen=60, processing_flags=_flags(clock_sync), recover=True, as_numpy=True
        )
        self.inlet.open_stream(timeout)
        self._scale = np.array([config.acc_scale] * 3 + [config.gyro_scale] * 3)

    def _channel_indices(self, n: int) -> np.ndarray:
        c = self.config
        if c.channels is not None:
            if max(c.channels) >= n:
                raise LslError(
                    f"[imu.{c.unit}] channels {c.channels}: stream {c.stream!r} has {n} channels (0–{n - 1})"
                )
            return np.asarray(c.channels)
        labels = [label.lower() for label in channel_labels(self.info)]
        if all(name in labels for name in IMU_CHANNEL_LABELS):
            return np.array([labels.index(name) for name in IMU_CHANNEL_LABELS])
        if n < 6:
            raise LslError(f"stream {c.stream!r} has {n} channels; an IMU stream needs acc_x..gyro_z (6)")
        return np.arange(6)

    def pull(self, timeout: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """``(t_lsl (N,), values (N, 6))`` available now (waiting up to ``timeout`` for the first)."""
        samples, stamps = self.inlet.pull_chunk(timeout=timeout, max_samples=512, min_samples=1)
        if samples is None or len(stamps) == 0:
            return np.zeros(0), np.zeros((0, 6))
        values = np.asarray(samples, dtype=float)[:, self.channels] * self._scale
        return np.asarray(stamps, dtype=float), values

    def close(self) -> None:
        self.inlet.close_stream()


def imu_outlet(name: str, unit: str, rate_hz: float, *, source_id: str = ""):
    """An IMU stream of ``unit`` in SI, as a device's LSL app publishes one (for the replay)."""
    lsl = pylsl()
    info = lsl.StreamInfo(name, IMU_STREAM_TYPE, 6, float(rate_hz), lsl.cf_double64, source_id or name)
    _describe_channels(info, IMU_CHANNEL_LABELS, ["m/s^2"] * 3 + ["rad/s"] * 3)
    info.desc().append_child_value("unit", unit)
    return lsl.StreamOutlet(info, chunk_size=1, max_buffered=60)


# ============================================================================ frame triggers
def frame_outlet(name: str, camera: str, rate_hz: float, *, video: str = ""):
    """A camera's frame-trigger stream: one int sample (the frame number) per frame, at its capture time."""
    lsl = pylsl()
    info = lsl.StreamInfo(name, FRAME_STREAM_TYPE, 1, float(rate_hz), lsl.cf_int32, name)
    _describe_channels(info, ["frame"], ["index"])
    info.desc().append_child_value("camera", camera)
    info.desc().append_child_value("video", video)
    return lsl.StreamOutlet(info, chunk_size=1, max_buffered=60)


class FrameTriggerInlet:
    """A camera's frame-trigger stream, read in its worker process."""

    def __init__(self, name: str, *, timeout: float = 30.0, clock_sync: bool = True) -> None:
        lsl = pylsl()
        self.name = name
        self.info = resolve(name, timeout=timeout)
        self.inlet = lsl.StreamInlet(self.info, max_buflen=60, processing_flags=_flags(clock_sync), recover=True)
        self.inlet.open_stream(timeout)

    def gone(self, timeout: float = 0.5) -> bool:
        """Whether the trigger stream's outlet has disappeared (its publisher, e.g. a replay, ended).

        The inlet recovers from a lost outlet, so silence alone cannot say it; a stream that no
        longer resolves by its name (and source) can.
        """
        try:
            resolve(self.name, source_id=self.info.source_id(), timeout=timeout)
        except LslError:
            return True
        return False

    def pull(self, timeout: float) -> tuple[int, float] | None:
        """``(frame number, capture time on the LSL clock)``, or None after ``timeout``."""
        sample, stamp = self.inlet.pull_sample(timeout=timeout)
        if sample is None:
            return None
        return int(sample[0]), float(stamp)

    def close(self) -> None:
        self.inlet.close_stream()


# ============================================================================ estimates
def estimate_channel_labels() -> tuple[list[str], list[str]]:
    """Labels and units of the 36 estimate channels."""
    units = ["degrees" if is_angular(n) else "metres" for n in COORDINATE_NAMES]
    labels = list(COORDINATE_NAMES) + [f"{n}_std" for n in COORDINATE_NAMES]
    return labels, units + units


class EstimateOutlet:
    """The published joint coordinates and their standard deviations (module docstring).

    Parameters
    ----------
    name : str
        Stream name, e.g. ``gaitsam_coordinates``.
    method : str
        The estimator, written into the stream's description.
    rate_hz : float
        Nominal rate; 0 (LSL's irregular rate) for estimates that follow free-running cameras.
    """

    def __init__(self, name: str, method: str, rate_hz: float, *, smoothed: bool, source_id: str = "") -> None:
        lsl = pylsl()
        info = lsl.StreamInfo(name, ESTIMATE_STREAM_TYPE, 36, float(rate_hz), lsl.cf_double64, source_id or name)
        labels, units = estimate_channel_labels()
        _describe_channels(info, labels, units)
        desc = info.desc()
        desc.append_child_value("method", method)
        desc.append_child_value("estimate", "smoothed" if smoothed else "filtered")
        desc.append_child_value("signs", "OpenSim (knee flexion negative)")
        desc.append_child_value("software", "gaitsam")
        self.outlet = lsl.StreamOutlet(info, chunk_size=1, max_buffered=60)

    def push(self, q: np.ndarray, q_std: np.ndarray, timestamp: float) -> None:
        """One estimate (SI, gaitsam order) at ``timestamp`` (LSL clock)."""
        values = np.concatenate([coordinates_to_degrees(q), coordinates_to_degrees(q_std)])
        self.outlet.push_sample(values.tolist(), timestamp)


def decode_estimate(values) -> tuple[np.ndarray, np.ndarray]:
    """``(q, q_std)`` in SI from one sample of an estimate stream."""
    values = np.asarray(values, dtype=float)
    return coordinates_from_degrees(values[:18]), coordinates_from_degrees(values[18:36])
