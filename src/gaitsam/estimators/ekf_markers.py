"""The marker observations of one EKF step, as the measurement rows take them.

:class:`MarkerMeasurement` is one observed (or held) marker pose; :class:`MarkerSet` the
observations of a step as arrays, one row per marker and camera (the form of
:func:`gaitsam.estimators.ekf_rows.build_rows` and
:func:`gaitsam.estimators.ekf_step_rows.step_rows`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.conventions import MARKER_ROLES


@dataclass
class MarkerMeasurement:
    """One observed (or held) marker pose in R0, from one camera."""

    unit: str
    role: str
    position: np.ndarray
    quaternion: np.ndarray  # (w, x, y, z)
    held: bool = False
    alt_position: np.ndarray | None = None  # the other solution of the planar pose (IPPE)
    alt_quaternion: np.ndarray | None = None


@dataclass
class MarkerSet:
    """The marker observations of one step as arrays, one row per marker (and camera).

    ``unit`` indexes :attr:`KinematicPredictor.units`, ``role`` indexes
    :data:`gaitsam.conventions.MARKER_ROLES` (0: central); ``alt_*`` hold the other
    solution of the planar pose problem (IPPE), NaN when there is none.
    """

    unit: np.ndarray
    role: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    held: np.ndarray
    alt_position: np.ndarray
    alt_quaternion: np.ndarray

    def __len__(self) -> int:
        return self.unit.size

    @classmethod
    def empty(cls) -> MarkerSet:
        return cls(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, bool),
                   np.zeros((0, 3)), np.zeros((0, 4)))  # fmt: skip

    @classmethod
    def concatenate(cls, sets: list[MarkerSet]) -> MarkerSet:
        sets = [m for m in sets if len(m)]
        if not sets:
            return cls.empty()
        if len(sets) == 1:
            return sets[0]
        return cls(*(np.concatenate([getattr(m, f) for m in sets]) for f in cls.__dataclass_fields__))

    def select(self, keep: np.ndarray) -> MarkerSet:
        return MarkerSet(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))

    @classmethod
    def from_measurements(cls, markers: list[MarkerMeasurement], units: tuple[str, ...]) -> MarkerSet:
        if not markers:
            return cls.empty()
        nan3, nan4 = np.full(3, np.nan), np.full(4, np.nan)
        return cls(
            np.array([units.index(m.unit) for m in markers]),
            np.array([MARKER_ROLES.index(m.role) for m in markers]),
            np.array([m.position for m in markers], dtype=float),
            np.array([m.quaternion for m in markers], dtype=float),
            np.array([m.held for m in markers]),
            np.array([nan3 if m.alt_position is None else m.alt_position for m in markers], dtype=float),
            np.array([nan4 if m.alt_quaternion is None else m.alt_quaternion for m in markers], dtype=float),
        )
