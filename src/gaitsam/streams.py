"""The streams of a trial: IMU samples and marker observations, and their merge in time.

Each stream keeps its own timestamps; nothing is resampled.  :func:`measurement_stream`
merges them for the online estimators, one :class:`ImuSample` or :class:`CameraFrame`
at a time.  Reading, checking and writing them as files is :mod:`gaitsam.session_files`.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from gaitsam.conventions import MARKER_ROLES, UNIT_NAMES, pose_from_position_quat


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


def measurement_stream(imu: dict[str, ImuStream], markers: MarkerObservations) -> Iterator[ImuSample | CameraFrame]:
    """All IMU samples and camera frames merged in time order.

    Ties go to the IMU samples first (in unit order), then camera frames (by camera
    name).  Each item keeps its stream's own timestamp; nothing is resampled.
    """
    sources: list[Iterator[tuple[float, int, int, ImuSample | CameraFrame]]] = []
    for k, (unit, stream) in enumerate(imu.items()):
        sources.append(_imu_items(unit, stream, k))
    sources.append((f.t, 1, 0, f) for f in markers.frames())
    for _, _, _, item in heapq.merge(*sources, key=lambda x: (x[0], x[1], x[2])):
        yield item


def _imu_items(unit: str, stream: ImuStream, rank: int) -> Iterator[tuple[float, int, int, ImuSample]]:
    for i, t in enumerate(stream.t.tolist()):
        yield t, 0, rank, ImuSample(t=t, unit=unit, acc=stream.acc[i], gyro=stream.gyro[i])
