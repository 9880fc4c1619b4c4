"""The EKF estimators: offline over a session, and online, one measurement at a time.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021.  :class:`EkfEstimator` (the base of
EKF-CA and EKF-FS) estimates offline by pushing the session's measurement stream
through :class:`OnlineEkf`, the streaming form, so that online and offline give the
same estimate.  When the filter steps is :mod:`gaitsam.estimators.ekf_schedule`;
each step is :class:`gaitsam.estimators.ekf_stepping.EkfRun`.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from gaitsam.estimators.base import Estimate, Estimator, OnlineEstimator
from gaitsam.estimators.ekf_kernels import warm_kernels
from gaitsam.estimators.ekf_process import ProcessModel
from gaitsam.estimators.ekf_rows import (
    RowVariances,
)
from gaitsam.estimators.ekf_schedule import ClockAlignment, Step, StepSchedule, is_frame
from gaitsam.estimators.ekf_stepping import EkfRun
from gaitsam.progress import TrialProgress
from gaitsam.trajectory import Trajectory

Monitor = Callable[[float, np.ndarray], bool]
"""Called with (t, q) at each output; returning True stops the run (tuning's early stop)."""


class EkfEstimator(Estimator):
    """Offline and online EKF over a session (shared by EKF-CA and EKF-FS).

    The offline estimate pushes the session's measurement stream through the online
    form (:class:`OnlineEkf`), so both give the same estimate on the same stream.
    """

    config: Any

    @abstractmethod
    def make_process_model(self) -> ProcessModel: ...

    @abstractmethod
    def row_variances(self) -> RowVariances: ...

    def extra_diagnostics(self, run: EkfRun) -> dict:
        return {}

    def warm_up_s(self) -> float | None:
        """Seconds of heel-IMU data the filter looks at before its first step (None: none)."""
        return None

    def warm_up(self, imu: dict[str, list]) -> None:
        """Look at the first :meth:`warm_up_s` seconds of IMU samples per unit (e.g. EKF-FS's ω_0)."""

    def estimate(self, session, *, monitor: Monitor | None = None) -> Trajectory:
        """Filter the whole trial; returns the estimates at the step times.

        ``monitor(t, q)`` is called at each output and may stop the run early by
        returning True (used by the tuning); the trajectory then ends there and
        ``diagnostics["stopped_early"]`` is True.
        """
        online = self.online(session)
        stopped = False
        n_out = 0
        progress = TrialProgress.of_session(
            f"{self.name or 'ekf'}: trial seconds filtered", session, self.progress_stream
        )
        for item in session.measurement_stream():
            online.feed(item)
            run = online.run
            progress.at(item.t)
            if run is None:
                continue
            if run.stopped:
                stopped = True
                break
            if monitor is not None and len(run.out_t) > n_out:
                n_out = len(run.out_t)
                if monitor(run.out_t[-1], run.out_q[-1]):
                    stopped = True
                    break
        traj = online.finish(flush=not stopped)
        progress.close()
        traj.diagnostics["stopped_early"] = stopped
        return traj

    def online(self, session) -> OnlineEkf:
        """Streaming form for the subject, cameras and clock offset of ``session``:
        push measurements in the order of :meth:`Session.measurement_stream`."""
        return OnlineEkf(self, session)


def session_cameras(session) -> tuple[str, ...]:
    """The cameras a capture waits for: the session's declared ones, else those in its markers."""
    cameras = tuple(getattr(session, "cameras", None) or ())
    if not cameras and getattr(session, "markers", None) is not None:
        cameras = tuple(session.markers.camera_names())
    return cameras


class OnlineEkf(OnlineEstimator):
    """Streaming EKF: ``push(ImuSample | CameraFrame) -> Estimate | None``.

    Measurements go through the session's clock alignment (IMU times on the camera
    clock, when ``apply_clock_offset``) and the step schedule of the config's
    ``stepping`` (:mod:`gaitsam.estimators.ekf_schedule`); ``push`` returns the
    estimate after the last step it completed, None when it completed none.  Nothing is
    returned before the first camera frame that sees a unit (x̂_0 needs it), nor during
    the estimator's warm-up (EKF-FS looks at the first seconds of the heel gyroscopes
    for ω_0, as offline), after which the held measurements are filtered at once.
    A diverged filter stops (``run.stopped``) and takes no further step.
    The compiled kernels are loaded at construction
    (:func:`gaitsam.estimators.ekf_kernels.warm_kernels`), so the first push does not pay it.
    """

    def __init__(self, estimator: EkfEstimator, session) -> None:
        warm_kernels()
        self.est = estimator
        self.subject = session.subject
        self.name = estimator.name or type(estimator).__name__.lower()
        cfg = estimator.config
        offset = getattr(session, "imu_to_camera_offset", None) if cfg.apply_clock_offset else None
        self.alignment = ClockAlignment(offset)
        self.schedule = StepSchedule(cfg.stepping, session_cameras(session))
        self.run: EkfRun | None = None
        self._limits = threadpool_limits(limits=cfg.blas_threads, user_api="blas")
        window = estimator.warm_up_s()
        self._warm_up = None if window is None else WarmUp(window, self.subject)
        if self._warm_up is None:
            self.run = EkfRun(estimator, self.subject)

    def feed(self, measurement) -> int:
        """Take one measurement; returns the number of filter steps it completed."""
        if self._warm_up is not None:
            if not self._warm_up.push(measurement):
                return 0
            return self._end_warm_up()
        return self._steps(self.alignment.push(measurement))

    def _end_warm_up(self) -> int:
        warm, self._warm_up = self._warm_up, None
        self.est.warm_up(warm.imu_window())
        self.run = EkfRun(self.est, self.subject)
        return sum(self._steps(self.alignment.push(m)) for m in warm.held)

    def _steps(self, items: list) -> int:
        n = 0
        for item in items:
            for step in self.schedule.push(item):
                n += self._step(step)
        return n

    def _step(self, step: Step) -> int:
        run = self.run
        if run.stopped:
            return 0
        if not run.initialised and (not step.frames or not run.initialise(step.t, step.frames)):
            return 0
        run.step(step.t, step.imu, step.frames)
        if run.diverged():
            run.stopped = True
        return 1

    def push(self, measurement) -> Estimate | None:
        wall = time.perf_counter()
        if not self.feed(measurement) or not self.run.initialised:
            return None
        return self._estimate(wall)

    def _estimate(self, wall: float) -> Estimate:
        run = self.run
        q, v, _, _ = run.process.joint_state(run.x, run.t)
        cov = run.process.q_covariance(run.x, run.P, run.t)
        return Estimate(
            t=run.t,
            q=q,
            v=v,
            q_std=np.sqrt(np.clip(np.diag(cov), 0.0, None)),
            latency_s=time.perf_counter() - wall,
        )

    def finish(self, *, flush: bool = True) -> Trajectory:
        """Filter what is still held (unless ``flush`` is False) and return the trajectory."""
        try:
            if flush:
                if self._warm_up is not None:
                    self._end_warm_up()
                n = self._steps(self.alignment.finish())
                for step in self.schedule.finish():
                    n += self._step(step)
        finally:
            self._limits.restore_original_limits()
        if self.run is None:
            raise ValueError("the filter produced no estimate: it received no measurement")
        traj = self.run.trajectory(self.name)
        traj.diagnostics["diverged"] = self.run.diverged()
        return traj


class WarmUp:
    """Measurements held until each heel IMU has delivered ``window_s`` seconds of samples.

    The samples of each unit within ``window_s`` of its first (the selection the
    offline estimate makes) go to :meth:`EkfEstimator.warm_up`.  A heel stream that
    stays silent ends the warm-up ``window_s + 2`` s after the first measurement.
    """

    def __init__(self, window_s: float, subject) -> None:
        self.window_s = float(window_s)
        self.heels = [u for u in ("heel_r", "heel_l") if u in subject.units]
        self.held: list = []
        self._first: dict[str, float] = {}
        self._done: set[str] = set()
        self._t0: float | None = None

    def push(self, item) -> bool:
        """Hold ``item``; True when the warm-up is complete (``item`` included)."""
        self.held.append(item)
        t = float(item.t)
        self._t0 = t if self._t0 is None else self._t0
        if not is_frame(item):
            first = self._first.setdefault(item.unit, t)
            if t - first > self.window_s:
                self._done.add(item.unit)
        return set(self.heels) <= self._done or t - self._t0 > self.window_s + 2.0

    def imu_window(self) -> dict[str, list]:
        """Per unit, the IMU samples within ``window_s`` of its first sample."""
        out: dict[str, list] = {}
        for item in self.held:
            if not is_frame(item) and item.t - self._first[item.unit] <= self.window_s:
                out.setdefault(item.unit, []).append(item)
        return out
