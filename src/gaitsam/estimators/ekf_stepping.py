"""EKF stepping: the filter over a session's asynchronous streams, offline and online.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C–D, III.A.

Stepping (how the filter meets asynchronous streams)
----------------------------------------------------
``stepping = "event"`` (default): the filter predicts to the time of each
measurement with that interval's own dt and updates with the rows of the
measurements stamped at that time only (an IMU sample of a unit: its a and Ω
rows; a camera frame: the p, q and c2 rows of the markers it saw, plus the c1
rows once per camera time).  Nothing is resampled and no sample is dropped: IMU
samples at 100 Hz and camera frames at 60 Hz keep their own clocks (DESIGN.md).

``stepping = "camera"``: the paper's own scheme (Sec. III.A: the C++ reader
sampled all VIMU data synchronously at 60 Hz): one step per camera time, with the
latest IMU sample of each unit (each sample used once, so a second camera a few
ms later does not count it again).  It drops 40 % of the IMU samples and is
offered to reproduce the paper and for speed.

The paper's Q is a per-step covariance at its 60 Hz step T_s.  With irregular
steps, Q is scaled by ``dt / reference_step_s`` so that the process noise per unit
of time is the paper's whatever the step rate (a random walk's variance grows
linearly with time).  c1 is applied once per camera time, i.e. at the paper's rate.

"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Callable, Iterable, Iterator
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

    Shared by :meth:`EkfEstimator.estimate` (steps grouped by timestamp) and
    :class:`OnlineEkf` (one step per pushed measurement).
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
        self._latest_imu: dict[str, tuple[np.ndarray, np.ndarray]] = {}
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


def grouped_by_time(items: Iterable) -> Iterator[tuple[float, list, list]]:
    """Consecutive measurements sharing one timestamp: ``(t, imu_samples, camera_frames)``."""
    t_cur, imu, frames = None, [], []
    for item in items:
        t = float(item.t)
        if t_cur is not None and t != t_cur:
            yield t_cur, imu, frames
            imu, frames = [], []
        t_cur = t
        (frames if hasattr(item, "observations") else imu).append(item)
    if t_cur is not None:
        yield t_cur, imu, frames


Monitor = Callable[[float, np.ndarray], bool]
"""Called with (t, q) at each output; returning True stops the run (tuning's early stop)."""


class EkfEstimator(Estimator):
    """Offline and online EKF over a session (shared by EKF-CA and EKF-FS)."""

    config: Any

    @abstractmethod
    def make_process_model(self) -> ProcessModel: ...

    @abstractmethod
    def row_variances(self) -> RowVariances: ...

    def extra_diagnostics(self, run: EkfRun) -> dict:
        return {}

    def prepare(self, session) -> None:
        """Hook to look at the session's streams before filtering (e.g. EKF-FS's ω_0)."""

    def estimate(self, session, *, monitor: Monitor | None = None) -> Trajectory:
        """Filter the whole trial; returns the estimates at the camera frame times.

        ``monitor(t, q)`` is called at each camera time and may stop the run early by
        returning True (used by the tuning); the trajectory then ends there and
        ``diagnostics["stopped_early"]`` is True.
        """
        self.prepare(session)
        run = EkfRun(self, session.subject)
        stopped = False
        with threadpool_limits(limits=self.config.blas_threads, user_api="blas"):
            for t, imu, frames in grouped_by_time(self._stream(session)):
                if self.config.stepping == "camera":
                    for s in imu:
                        run._latest_imu[s.unit] = s
                    if not frames:
                        continue
                    # Each held sample is used once: two cameras a few ms apart must not
                    # count the same IMU sample twice.
                    imu = list(run._latest_imu.values())
                    run._latest_imu.clear()
                if not run.initialised:
                    if not frames or not run.initialise(t, frames):
                        continue
                run.step(t, imu, frames)
                if run.diverged():
                    stopped = True
                    break
                if monitor is not None and frames and monitor(run.t, run.out_q[-1]):
                    stopped = True
                    break
        traj = run.trajectory(self.name or type(self).__name__.lower())
        traj.diagnostics["stopped_early"] = stopped
        traj.diagnostics["diverged"] = run.diverged()
        return traj

    def _stream(self, session) -> Iterator:
        offset = session.imu_to_camera_offset if self.config.apply_clock_offset else None
        if not offset:
            yield from session.measurement_stream()
            return
        # IMU times on the camera clock (Session.imu_to_camera_offset), merged again in time order.
        from gaitsam.session import ImuSample

        items = []
        for item in session.measurement_stream():
            if hasattr(item, "observations"):
                items.append((item.t, 1, item))
            else:
                items.append((item.t + offset, 0, ImuSample(item.t + offset, item.unit, item.acc, item.gyro)))
        items.sort(key=lambda x: (x[0], x[1]))
        for _, _, item in items:
            yield item

    def online(self, session) -> OnlineEkf:
        """Streaming form for the subject of ``session``: push measurements in time order."""
        self.prepare(session)
        return OnlineEkf(self, session.subject)


class OnlineEkf(OnlineEstimator):
    """Streaming EKF: ``push(ImuSample | CameraFrame) -> Estimate | None``.

    Each push is one filter step (``stepping="event"``): predict to the
    measurement's time, update with its rows.  With ``stepping="camera"``, IMU
    samples are held and the step happens at the next camera frame.  Nothing is
    returned before the first camera frame that sees a unit (x̂_0 needs it).
    """

    def __init__(self, estimator: EkfEstimator, subject) -> None:
        self.run = EkfRun(estimator, subject)
        self.name = estimator.name or type(estimator).__name__.lower()
        self._limits = threadpool_limits(limits=estimator.config.blas_threads, user_api="blas")

    def push(self, measurement) -> Estimate | None:
        wall = time.perf_counter()
        run = self.run
        is_frame = hasattr(measurement, "observations")
        imu, frames = ([], [measurement]) if is_frame else ([measurement], [])
        if run.cfg.stepping == "camera":
            if not is_frame:
                run._latest_imu[measurement.unit] = measurement
                return None
            imu = list(run._latest_imu.values())
            run._latest_imu.clear()
        if not run.initialised:
            if not is_frame or not run.initialise(float(measurement.t), frames):
                return None
        run.step(float(measurement.t), imu, frames)
        q, v, _, _ = run.process.joint_state(run.x, run.t)
        cov = run.process.q_covariance(run.x, run.P, run.t)
        return Estimate(
            t=run.t,
            q=q,
            v=v,
            q_std=np.sqrt(np.clip(np.diag(cov), 0.0, None)),
            latency_s=time.perf_counter() - wall,
        )

    def finish(self) -> Trajectory:
        self._limits.restore_original_limits()
        return self.run.trajectory(self.name)
