"""The one place where the live chain meets the estimators.

Everything ``gaitsam live`` asks of an estimator goes through :class:`LiveEstimator`:
build the online form for a session header (a live run has no complete session),
push measurements in time order, collect the filtered and smoothed estimates, finish.
A change of the estimator API is a change here only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SMOOTHER_METHODS = ("fixed-lag", "isam2")
"""Methods whose online form can release smoothed (delayed) estimates besides the filtered ones."""


@dataclass
class LiveEstimate:
    """One estimate as the live chain publishes it.

    Attributes
    ----------
    t : float
        Session time of the estimate (s).
    q : (18,) array
        Coordinates, gaitsam order, SI, OpenSim signs.
    q_std : (18,) array
        Marginal standard deviations; NaN where the estimator gives none.
    smoothed : bool
        A delayed (fixed-lag smoothed) estimate rather than the filtered one.
    """

    t: float
    q: np.ndarray
    q_std: np.ndarray
    smoothed: bool = False


def _as_live(estimate: Any) -> LiveEstimate:
    q = np.asarray(estimate.q, dtype=float)
    std = estimate.q_std
    std = np.full(q.size, np.nan) if std is None else np.asarray(std, dtype=float)
    return LiveEstimate(t=float(estimate.t), q=q, q_std=std, smoothed=bool(getattr(estimate, "smoothed", False)))


class LiveEstimator:
    """An online estimator fed one measurement at a time.

    Parameters
    ----------
    method : str
        ``fixed-lag``, ``isam2``, ``ekf-ca`` or ``ekf-fs``.
    config : path, optional
        Estimator config TOML.
    overrides : dict, optional
        Config fields to override.
    header : Session
        The live session's header (subject, units, cameras, clock offset; empty streams).
    filtered_std : bool
        For the smoothers: compute the marginal standard deviation of each filtered
        estimate (one covariance query per frame), which the outlet publishes.
    """

    def __init__(
        self,
        method: str,
        config: str | Path | None,
        overrides: dict[str, Any] | None,
        header: Any,
        *,
        filtered_std: bool = True,
    ) -> None:
        from gaitsam.estimators.registry import make_estimator

        overrides = dict(overrides or {})
        if method in SMOOTHER_METHODS and filtered_std:
            online = dict(overrides.get("online") or _config_online_table(config))
            online.setdefault("filtered_std", True)
            overrides["online"] = online
        self.method = method
        self.header = header
        self.estimator = make_estimator(method, config, overrides)
        self.stream = self.estimator.online(header)
        self.smoothed_available = method in SMOOTHER_METHODS
        self._finished: list = []

    def restart(self) -> None:
        """Start a new online stream (after a failure); what the old one estimated is kept for :meth:`finish`."""
        try:
            self._finished.append(self.stream.finish())
        except Exception:
            pass  # nothing was estimated, or the failed stream cannot say
        self.stream = self.estimator.online(self.header)

    def push(self, measurement: Any) -> LiveEstimate | None:
        """One ``ImuSample`` or ``CameraFrame`` (in time order); the filtered estimate, if any."""
        estimate = self.stream.push(measurement)
        return None if estimate is None else _as_live(estimate)

    def skip(self, frame: Any) -> None:
        """A camera frame recorded but not estimated: the smoothers open no IMU-only node over its time.

        The live chain no longer calls it (it made the smoother re-start the node after
        each gap from one frame's unit poses, and diverge: :class:`gaitsam.live.runner.LiveChain`);
        :func:`gaitsam.live.calls.replay_calls` does, to replay calls recorded before.
        """
        skip = getattr(self.stream, "skip", None)
        if skip is not None:
            skip(frame)

    def pop_smoothed(self) -> list[LiveEstimate]:
        """Smoothed estimates released since the last call (smoothers only)."""
        if not self.smoothed_available:
            return []
        return [_as_live(e) for e in self.stream.pop_smoothed()]

    def finish(self):
        """The trajectory so far (:class:`gaitsam.trajectory.Trajectory`).

        After restarts, the streams' trajectories one after the other; where each began
        is in ``diagnostics["segment_starts_s"]``.
        """
        segments = list(self._finished)
        try:
            segments.append(self.stream.finish())
        except ValueError:
            if not segments:
                raise  # nothing was estimated at all
        return _concatenate(segments)

    def config_dict(self) -> dict:
        """The estimator's config, for the results' provenance."""
        from gaitsam.results import estimator_config_dict

        return estimator_config_dict(self.estimator)


def _concatenate(segments: list):
    """One trajectory from the trajectories of successive online streams (after restarts)."""
    from gaitsam.trajectory import Trajectory

    if len(segments) == 1:
        return segments[0]

    def joined(name):
        parts = [getattr(s, name) for s in segments]
        return None if any(p is None for p in parts) else np.concatenate(parts)

    diagnostics = {k: v for k, v in segments[-1].diagnostics.items() if not isinstance(v, np.ndarray)}
    filtered = [s.diagnostics.get("q_filtered") for s in segments]
    if all(f is not None and len(f) == len(s) for f, s in zip(filtered, segments, strict=True)):
        diagnostics["q_filtered"] = np.concatenate(filtered)
    diagnostics["segment_starts_s"] = np.array([float(s.t[0]) for s in segments])
    return Trajectory(
        t=np.concatenate([s.t for s in segments]),
        q=np.concatenate([s.q for s in segments]),
        v=joined("v"),
        a=joined("a"),
        q_cov=joined("q_cov"),
        method=segments[-1].method,
        diagnostics=diagnostics,
    )


def _config_online_table(config: str | Path | None) -> dict:
    """The ``[online]`` table of an estimator config file (empty without one)."""
    if config is None:
        return {}
    import tomllib

    try:
        return dict(tomllib.loads(Path(config).read_text(encoding="utf-8")).get("online", {}))
    except (OSError, tomllib.TOMLDecodeError):
        return {}  # make_estimator reports the file's problem with its name
