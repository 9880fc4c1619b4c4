"""EKF stepping: the filter over a session's asynchronous streams, offline and online.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C–D, III.A.

- :class:`EkfRun`: the filter's state, one predict and one update per step, its
  outputs and diagnostics;
- :class:`OnlineEkf`: the streaming form, and :class:`EkfEstimator`, whose offline
  estimate pushes the session's stream through it (so that online and offline give
  the same estimate);
- when the filter steps is :mod:`gaitsam.estimators.ekf_schedule`.

The paper's Q is a per-step covariance at its 60 Hz step T_s.  With other steps, Q is
scaled by ``dt / reference_step_s`` so that the process noise per unit of time is the
paper's whatever the step rate (a random walk's variance grows linearly with time).
c1 is applied once per step with camera frames (at the paper's rate with
``stepping = "capture"``).
"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.stats
from threadpoolctl import threadpool_limits

from gaitsam.conventions import (
    MARKER_ROLES,
    quat_xyzw_to_wxyz,
)
from gaitsam.estimators.base import Estimate, Estimator, OnlineEstimator
from gaitsam.estimators.ekf_process import ProcessModel, kalman_update
from gaitsam.estimators.ekf_rows import (
    KIND_NAMES,
    KinematicPredictor,
    MarkerMeasurement,
    Rows,
    RowVariances,
    align_sign,
    build_rows,
)
from gaitsam.estimators.ekf_schedule import ClockAlignment, Step, StepSchedule, is_frame
from gaitsam.model import LowerLimbModel
from gaitsam.trajectory import Trajectory


# ============================================================================ stepping
@dataclass
class StepLog:
    """Per-step diagnostics (one entry per filter step)."""

    t: list[float] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    dof: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    camera: list[bool] = field(default_factory=list)
    innovation_rms: list[np.ndarray] = field(default_factory=list)  # per row kind, prior, before gating


class EkfRun:
    """The filter's state machine: initialise, then predict/update per step.

    Driven by :class:`OnlineEkf` (which :meth:`EkfEstimator.estimate` also uses) with
    the steps of :class:`~gaitsam.estimators.ekf_schedule.StepSchedule`.
    """

    def __init__(self, estimator: EkfEstimator, subject) -> None:
        self.est = estimator
        self.cfg = estimator.config
        self.model = LowerLimbModel(subject)
        self.predictor = KinematicPredictor(self.model)
        self.units = self.predictor.units
        self.process = estimator.make_process_model()
        self.variances = estimator.row_variances()
        p_gate = self.cfg.marker_gate_probability
        self.gate = None if p_gate is None else float(scipy.stats.chi2.ppf(p_gate, 7))
        self.n_gated = 0
        limit = self.cfg.knee_extension_limit_deg
        self.knee_limit = None if limit is None else (np.deg2rad(limit), np.deg2rad(self.cfg.knee_limit_std_deg) ** 2)
        self.bracelet = {
            u: {
                role: np.concatenate(
                    [
                        subject.units[u].unit_T_marker(role)[:3, 3],
                        quat_xyzw_to_wxyz(pin.Quaternion(subject.units[u].unit_T_marker(role)[:3, :3]).coeffs()),
                    ]
                )
                for role in MARKER_ROLES
                if role != "central"
            }
            for u in self.units
        }
        self._side_T_unit = {
            (u, role): np.linalg.inv(subject.units[u].unit_T_marker(role)) for u in self.units for role in MARKER_ROLES
        }
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self.t0: float | None = None
        self._last_c1_t: float | None = None
        self._last_markers: dict[str, list[MarkerMeasurement]] = {}
        self.stopped = False  # diverged: no further step
        self.log = StepLog()
        # Outputs at camera times.
        self.out_t: list[float] = []
        self.out_q: list[np.ndarray] = []
        self.out_v: list[np.ndarray] = []
        self.out_a: list[np.ndarray] = []
        self.out_cov: list[np.ndarray] = []
        self.residuals: dict[str, list] = {}

    # ------------------------------------------------------------------ helpers
    def _measurements_of(self, frames: list) -> list[MarkerMeasurement]:
        out = []
        for frame in frames:
            obs = frame.observations
            for i in range(len(obs)):
                unit, role = str(obs.unit[i]), str(obs.role[i])
                if unit not in self.units or role not in MARKER_ROLES:
                    continue
                m = MarkerMeasurement(unit, role, obs.position[i].copy(), obs.quaternion[i].copy())
                if self.cfg.resolve_flips and np.all(np.isfinite(obs.alt_quaternion[i])):
                    m.alt_position = obs.alt_position[i].copy()
                    m.alt_quaternion = obs.alt_quaternion[i].copy()
                out.append(m)
        return out

    def unit_pose_from_marker(self, m: MarkerMeasurement) -> np.ndarray:
        """``w_T_unit`` implied by one marker observation (through the bracelet calibration)."""
        T = np.eye(4)
        T[:3, :3] = pin.Quaternion(m.quaternion[0], *m.quaternion[1:]).toRotationMatrix()
        T[:3, 3] = m.position
        return T @ self._side_T_unit[(m.unit, m.role)]

    def initialise(self, t: float, frames: list) -> bool:
        """x̂_0 from inverse geometry on the first frame(s) that see a unit (Sec. II.D)."""
        measurements = self._measurements_of(frames)
        if not measurements:
            return False
        poses: dict[str, np.ndarray] = {}
        for role in MARKER_ROLES:  # central markers first, side markers stand in
            for m in measurements:
                if m.role == role and m.unit not in poses:
                    poses[m.unit] = self.unit_pose_from_marker(m)
        q0 = self.model.inverse_geometry(poses)
        self.x, self.P = self.process.initial_state(q0, t)
        self.t = self.t0 = t
        return True

    @property
    def initialised(self) -> bool:
        return self.x is not None

    # ------------------------------------------------------------------ one step
    def step(self, t: float, imu_samples: list, frames: list) -> None:
        """Predict to t, then update with the rows of ``imu_samples`` and ``frames``."""
        wall = time.perf_counter()
        if t < self.t - 1e-12:
            raise ValueError(f"measurement at t = {t:.6f} s arrived after t = {self.t:.6f} s; push in time order")
        cfg = self.cfg
        self.process.predict(self.x, self.P, max(t - self.t, 0.0))
        self.t = max(t, self.t)
        markers = self._measurements_of(frames)
        if frames:
            seen = {m.unit for m in markers}
            for u in self.units:
                if u in seen:
                    self._last_markers[u] = [m for m in markers if m.unit == u]
                elif cfg.occlusion == "hold" and u in self._last_markers:
                    # Paper Sec. II.D: all three markers lost → previous values, R = 1e3.
                    for m in self._last_markers[u]:
                        markers.append(MarkerMeasurement(m.unit, m.role, m.position, m.quaternion, held=True))
        with_c1 = bool(frames) and (self._last_c1_t is None or t > self._last_c1_t)
        if with_c1:
            self._last_c1_t = t
        imu = [(s.unit, s.acc, s.gyro) for s in imu_samples if s.unit in self.units]
        q, v, a, b = self.process.joint_state(self.x, self.t)
        rows = build_rows(
            self.predictor,
            q,
            v,
            a,
            b,
            markers=markers,
            imu=imu,
            with_c1=with_c1,
            variances=self.variances,
            bracelet=self.bracelet,
            constraint_form=cfg.constraint_form,
            knee_limit=self.knee_limit,
        )
        nis, dof = float("nan"), 0
        innov = np.full(len(KIND_NAMES), np.nan)
        for kind in np.unique(rows.kind):
            innov[kind] = np.sqrt(np.mean(rows.innovation[rows.kind == kind] ** 2))
        self.log.innovation_rms.append(innov)
        if len(rows) and self.gate is not None:
            rows = self._gated(rows)
        if len(rows):
            H = self.process.state_jacobian(rows, self.x, self.t)
            res = kalman_update(self.x, self.P, H, rows.innovation, rows.variance, joseph=cfg.update_form == "joseph")
            nis, dof = res.nis, res.dof
            self.process.normalise(self.x)
        self.log.t.append(self.t)
        self.log.nis.append(nis)
        self.log.dof.append(dof)
        self.log.camera.append(bool(frames))
        if cfg.track_residuals:
            self._track(markers, imu)
        self.log.seconds.append(time.perf_counter() - wall)
        if frames:
            self._output()

    def _gated(self, rows: Rows) -> Rows:
        """Drop marker measurements whose Mahalanobis distance exceeds the χ² gate."""
        H = self.process.state_jacobian(rows, self.x, self.t)
        S = H @ self.P @ H.T
        S[np.diag_indices_from(S)] += rows.variance
        keep = np.ones(len(rows), dtype=bool)
        for g in np.unique(rows.group[rows.group >= 0]):
            idx = np.flatnonzero(rows.group == g)
            nu = rows.innovation[idx]
            try:
                d2 = float(nu @ np.linalg.solve(S[np.ix_(idx, idx)], nu))
            except np.linalg.LinAlgError:
                continue
            if d2 > self.gate:
                keep[idx] = False
        self.n_gated += int(np.count_nonzero(~keep))
        return rows if keep.all() else rows.select(keep)

    def _track(self, markers: list[MarkerMeasurement], imu: list) -> None:
        """Posterior tracking residuals (measured − predicted) per unit: paper Fig. 6."""
        q, v, a, b = self.process.joint_state(self.x, self.t)
        central = [m for m in markers if m.role == "central" and not m.held]
        imu_units = [s[0] for s in imu]
        poses, imus = self.predictor.evaluate(q, v, a, [m.unit for m in central], imu_units, jacobians=False)
        for m in central:
            k = poses[m.unit]
            self.residuals.setdefault(f"residual_p_{m.unit}", []).append((self.t, *(m.position - k.p)))
            dq = align_sign(m.quaternion, k.quat) - k.quat
            self.residuals.setdefault(f"residual_q_{m.unit}", []).append((self.t, *dq))
        for unit, acc, gyro in imu:
            ui = self.units.index(unit)
            pred = imus[unit]
            r_acc = acc - pred.acc - b[3 * ui : 3 * ui + 3]
            self.residuals.setdefault(f"residual_acc_{unit}", []).append((self.t, *r_acc))
            self.residuals.setdefault(f"residual_gyro_{unit}", []).append((self.t, *(gyro - pred.gyro)))

    def _output(self) -> None:
        q, v, a, _ = self.process.joint_state(self.x, self.t)
        if self.out_t and self.out_t[-1] == self.t:
            self.out_q[-1], self.out_v[-1], self.out_a[-1] = q, v, a
            self.out_cov[-1] = self.process.q_covariance(self.x, self.P, self.t)
            return
        self.out_t.append(self.t)
        self.out_q.append(q)
        self.out_v.append(v)
        self.out_a.append(a)
        self.out_cov.append(self.process.q_covariance(self.x, self.P, self.t))

    def diverged(self) -> bool:
        return not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(np.diagonal(self.P))))

    # ------------------------------------------------------------------ result
    def trajectory(self, method: str) -> Trajectory:
        if not self.out_t:
            raise ValueError("the filter produced no estimate: no camera frame saw any unit")
        seconds = np.asarray(self.log.seconds)
        span = self.out_t[-1] - self.out_t[0] if len(self.out_t) > 1 else 0.0
        diagnostics: dict[str, Any] = {
            "step_t": np.asarray(self.log.t),
            "nis": np.asarray(self.log.nis),
            "nis_dof": np.asarray(self.log.dof),
            "step_seconds": seconds,
            "step_is_camera": np.asarray(self.log.camera),
            "innovation_rms_by_kind": np.asarray(self.log.innovation_rms).reshape(-1, len(KIND_NAMES)),
            "innovation_kinds": list(KIND_NAMES),
            "n_steps": int(seconds.size),
            "step_time_median_ms": float(np.median(seconds) * 1e3) if seconds.size else float("nan"),
            "step_time_p95_ms": float(np.percentile(seconds, 95) * 1e3) if seconds.size else float("nan"),
            "filter_seconds": float(seconds.sum()),
            "real_time_factor": float(span / seconds.sum()) if seconds.sum() > 0 else float("nan"),
            "stepping": self.cfg.stepping,
            "occlusion": self.cfg.occlusion,
            "state_dimension": int(self.process.n),
            "gated_rows": int(self.n_gated),
        }
        for key, rows in self.residuals.items():
            arr = np.asarray(rows, dtype=float)
            diagnostics[key] = arr
            diagnostics[f"{key}_rms"] = float(np.sqrt(np.mean(np.sum(arr[:, 1:] ** 2, axis=1))))
        diagnostics.update(self.est.extra_diagnostics(self))
        return Trajectory(
            t=np.asarray(self.out_t),
            q=np.asarray(self.out_q),
            v=np.asarray(self.out_v),
            a=np.asarray(self.out_a),
            q_cov=np.asarray(self.out_cov),
            method=method,
            diagnostics=diagnostics,
        )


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
        for item in session.measurement_stream():
            online.feed(item)
            run = online.run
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
    """

    def __init__(self, estimator: EkfEstimator, session) -> None:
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
