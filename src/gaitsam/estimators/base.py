"""The interface every estimator shares (docs/architecture.md, "Rules that keep it simple").

- A small config dataclass per estimator, loadable from TOML and ``--set``
  overrides by each field's declared type (:func:`gaitsam.config.load_config`,
  re-exported here), validated on construction with messages that name the field.
- ``Estimator(config).estimate(session) -> Trajectory``: offline, whole trial.
- ``estimator.online(session_meta)`` returns an :class:`OnlineEstimator` whose
  ``push(measurement)`` takes one time-stamped measurement (an IMU sample or a
  camera frame's marker observations) and returns the current estimate, or None
  when the measurement produced no new state.

Estimators never see the truth: they are given a
:class:`~gaitsam.session.SessionInput` (a session without its truth: subject,
calibration and sensor streams), by :mod:`gaitsam.pipeline`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

# The typed config loader and its checks live in gaitsam.config; re-exported here for the estimators.
from gaitsam.config import ConfigError, check_positive, load_config
from gaitsam.trajectory import Trajectory

__all__ = ["ConfigError", "Estimate", "Estimator", "OnlineEstimator", "check_positive", "load_config"]


@dataclass
class Estimate:
    """One online estimate.

    Attributes
    ----------
    t : float
        Time of the estimate (s).
    q : (18,) array
    v : (18,) array or None
    q_std : (18,) array or None
        Marginal standard deviation of q, when available.
    latency_s : float
        Wall time spent in the ``push`` that produced it.
    smoothed : bool
        True for a fixed-lag smoothed (delayed) estimate, False for the filtered one.
    """

    t: float
    q: np.ndarray
    v: np.ndarray | None = None
    q_std: np.ndarray | None = None
    latency_s: float = 0.0
    smoothed: bool = False


class OnlineEstimator(ABC):
    """Streaming form: feed measurements in time order, read estimates as they come."""

    @abstractmethod
    def push(self, measurement: Any) -> Estimate | None:
        """Take one measurement (an ``ImuSample`` or a ``CameraFrame`` of
        :mod:`gaitsam.session`) and return the current estimate, if any."""

    @abstractmethod
    def finish(self) -> Trajectory:
        """Return everything estimated so far as a `Trajectory` (smoothed where possible)."""


class Estimator(ABC):
    """Offline estimator: one action method, ``estimate``."""

    name: str = ""
    progress_stream: Any = None
    """Where ``estimate`` writes its progress (:class:`gaitsam.progress.Progress` lines:
    windows of the batch, trial seconds of the filters); None, the default, is silent.
    Set by :mod:`gaitsam.pipeline` for ``gaitsam run``."""

    @abstractmethod
    def estimate(self, session: Any) -> Trajectory:
        """Estimate the whole trial of ``session`` and return its `Trajectory`."""

    def online(self, session: Any) -> OnlineEstimator:
        """Streaming estimator for the subject and calibration of ``session``."""
        raise NotImplementedError(f"{type(self).__name__} has no online form")
