"""One EKF step: predict, measurement rows, update (Eq. 4, 3, 8), and the run's outputs.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C–D.  :class:`EkfRun` holds the
filter's state, takes one step at a time (the steps come from
:mod:`gaitsam.estimators.ekf_schedule`, driven by
:mod:`gaitsam.estimators.ekf_estimator`) and collects the outputs and diagnostics.

The paper's Q is a per-step covariance at its 60 Hz step T_s.  With other steps, Q is
scaled by ``dt / reference_step_s`` so that the process noise per unit of time is the
paper's whatever the step rate (a random walk's variance grows linearly with time).
c1 is applied once per step with camera frames (at the paper's rate with
``stepping = "capture"``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.stats

from gaitsam.conventions import (
    MARKER_ROLES,
    quat_xyzw_to_wxyz,
)
from gaitsam.estimators.ekf_markers import MarkerSet
from gaitsam.estimators.ekf_process import kalman_update, kalman_update_literal
from gaitsam.estimators.ekf_rows import (
    KIND_NAMES,
    KinematicPredictor,
    Rows,
    bracelet_table,
    build_rows,
    compress_marker_rows,
)
from gaitsam.estimators.ekf_step_rows import step_rows
from gaitsam.model import LowerLimbModel
from gaitsam.trajectory import Trajectory

if TYPE_CHECKING:
    from gaitsam.estimators.ekf_estimator import EkfEstimator

_ROLE_INDEX = {role: i for i, role in enumerate(MARKER_ROLES)}
_INDEX_CACHE_SIZE = 256


# ============================================================================ stepping
@dataclass
class StepLog:
    """Per-step diagnostics (one entry per filter step)."""

    t: list[float] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    dof: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    camera: list[bool] = field(default_factory=list)
    # Σν² and the number of rows per row kind (prior, before gating); their RMS is taken at the end.
    kind_sum_squares: list[np.ndarray] = field(default_factory=list)
    kind_counts: list[np.ndarray] = field(default_factory=list)

    def innovation_rms(self) -> np.ndarray:
        """(steps, kinds): RMS prior innovation per row kind, NaN for a kind without rows."""
        sums = np.asarray(self.kind_sum_squares).reshape(-1, len(KIND_NAMES))
        counts = np.asarray(self.kind_counts).reshape(-1, len(KIND_NAMES))
        return np.sqrt(sums / np.where(counts > 0, counts, np.nan))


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
        self._ref_table = bracelet_table(self.bracelet, self.units)
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self.t0: float | None = None
        self._last_c1_t: float | None = None
        self._last_markers: dict[int, MarkerSet] = {}
        self._unit_index = {u: i for i, u in enumerate(self.units)}
        self._index_cache: dict[tuple, tuple] = {}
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
    def _imu_arrays(self, samples: list) -> dict[str, np.ndarray]:
        """The step's IMU samples of the model's units as arrays (unit index, acc, gyro)."""
        samples = [s for s in samples if s.unit in self._unit_index]
        if not samples:
            return {"imu_unit": np.zeros(0, int), "imu_acc": np.zeros((0, 3)), "imu_gyro": np.zeros((0, 3))}
        return {
            "imu_unit": np.array([self._unit_index[s.unit] for s in samples]),
            "imu_acc": np.array([s.acc for s in samples], dtype=float),
            "imu_gyro": np.array([s.gyro for s in samples], dtype=float),
        }

    def _measurements_of(self, frames: list) -> MarkerSet:
        """The frames' observations of the model's units as one :class:`MarkerSet`, in frame order."""
        parts = [f.observations for f in frames if len(f.observations)]
        if not parts:
            return MarkerSet.empty()
        # The frames' rows stacked first (a capture has one frame per camera), then filtered once.
        if len(parts) == 1:
            (obs,) = parts
            position, quaternion, alt_q, alt_p = obs.position, obs.quaternion, obs.alt_quaternion, obs.alt_position
        else:
            position = np.concatenate([o.position for o in parts])
            quaternion = np.concatenate([o.quaternion for o in parts])
            alt_q = np.concatenate([o.alt_quaternion for o in parts])
            alt_p = np.concatenate([o.alt_position for o in parts])
        unit, role, keep = self._unit_role_indices(parts)
        n = unit.size
        if not n:
            return MarkerSet.empty()
        alt_q, alt_p = alt_q[keep], alt_p[keep]
        if not self.cfg.resolve_flips:
            alt_q, alt_p = np.full_like(alt_q, np.nan), np.full_like(alt_p, np.nan)
        else:
            bad = ~np.isfinite(alt_q).all(axis=1)
            if bad.any():
                alt_q, alt_p = alt_q.copy(), alt_p.copy()
                alt_q[bad], alt_p[bad] = np.nan, np.nan
        return MarkerSet(unit, role, position[keep], quaternion[keep], np.zeros(n, dtype=bool), alt_p, alt_q)

    def _unit_role_indices(self, parts: list) -> tuple[np.ndarray, np.ndarray, np.ndarray | slice]:
        """Unit and role indices of the stacked rows of ``parts`` that are the model's markers,
        and which rows those are (a mask, or all rows).

        Captures mostly see the same markers in the same order, so the answer is kept per
        sequence of (unit, role) names (at most :data:`_INDEX_CACHE_SIZE` sequences; read-only).
        """
        key = tuple((o.unit.tobytes(), o.role.tobytes(), o.unit.dtype.itemsize, o.role.dtype.itemsize) for o in parts)
        hit = self._index_cache.get(key)
        if hit is not None:
            return hit
        index = self._unit_index
        unit = np.array([index.get(u, -1) for o in parts for u in o.unit.tolist()], dtype=int)
        role = np.array([_ROLE_INDEX.get(r, -1) for o in parts for r in o.role.tolist()], dtype=int)
        keep = (unit >= 0) & (role >= 0)
        if keep.all():
            keep = slice(None)
        unit, role = unit[keep], role[keep]
        unit.flags.writeable = role.flags.writeable = False
        if len(self._index_cache) >= _INDEX_CACHE_SIZE:
            self._index_cache.clear()
        self._index_cache[key] = unit, role, keep
        return unit, role, keep

    def unit_pose_from_marker(self, unit: int, role: int, position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
        """``w_T_unit`` implied by one marker observation (through the bracelet calibration)."""
        T = np.eye(4)
        T[:3, :3] = pin.Quaternion(quaternion[0], *quaternion[1:]).toRotationMatrix()
        T[:3, 3] = position
        return T @ self._side_T_unit[(self.units[unit], MARKER_ROLES[role])]

    def initialise(self, t: float, frames: list) -> bool:
        """x̂_0 from inverse geometry on the first frame(s) that see a unit (Sec. II.D)."""
        ms = self._measurements_of(frames)
        if not len(ms):
            return False
        poses: dict[str, np.ndarray] = {}
        for role in range(len(MARKER_ROLES)):  # central markers first, side markers stand in
            for i in np.flatnonzero(ms.role == role):
                unit = self.units[ms.unit[i]]
                if unit not in poses:
                    poses[unit] = self.unit_pose_from_marker(ms.unit[i], role, ms.position[i], ms.quaternion[i])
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
            seen = set(markers.unit.tolist())
            held = []
            for ui in range(len(self.units)):
                if ui in seen:
                    self._last_markers[ui] = markers  # the unit's markers of this step, selected if needed
                elif cfg.occlusion == "hold" and ui in self._last_markers:
                    # Paper Sec. II.D: all three markers lost → previous values, R = 1e3.
                    last = self._last_markers[ui]
                    last = last.select((last.unit == ui) & ~last.held)
                    nan = np.full_like(last.alt_quaternion, np.nan)
                    held.append(
                        replace(last, held=np.ones(len(last), bool), alt_quaternion=nan, alt_position=nan[:, :3])
                    )
            markers = MarkerSet.concatenate([markers, *held])
        with_c1 = bool(frames) and (self._last_c1_t is None or t > self._last_c1_t)
        if with_c1:
            self._last_c1_t = t
        q, v, a, b = self.process.joint_state(self.x, self.t)
        nis, dof = float("nan"), 0
        if self.gate is None and cfg.update_form != "literal":
            # The default path: marker rows compressed as they are built.
            step = step_rows(
                self.predictor, q, v, a, b, markers=markers, **self._imu_arrays(imu_samples), with_c1=with_c1,
                variances=self.variances, ref_table=self._ref_table, squared=cfg.constraint_form == "squared",
                knee_limit=self.knee_limit,
            )  # fmt: skip
            self.log.kind_sum_squares.append(step.kind_sum_squares)
            self.log.kind_counts.append(step.kind_counts)
            rows = step.rows  # compressed as built
        else:
            rows = build_rows(
                self.predictor, q, v, a, b, markers=markers,
                imu=[(s.unit, s.acc, s.gyro) for s in imu_samples if s.unit in self._unit_index], with_c1=with_c1,
                variances=self.variances, bracelet=self.bracelet, constraint_form=cfg.constraint_form,
                knee_limit=self.knee_limit,
            )  # fmt: skip
            self.log.kind_counts.append(np.bincount(rows.kind, minlength=len(KIND_NAMES)))
            self.log.kind_sum_squares.append(
                np.bincount(rows.kind, weights=rows.innovation**2, minlength=len(KIND_NAMES))
            )
            if len(rows) and self.gate is not None:
                rows = self._gated(rows)
            if cfg.update_form != "literal":
                rows = compress_marker_rows(rows)
        if len(rows) and cfg.update_form == "literal":
            H = self.process.state_jacobian(rows, self.x, self.t)
            res = kalman_update_literal(self.x, self.P, H, rows.innovation, rows.variance)
            nis, dof = res.nis, res.dof
            self.process.normalise(self.x)
        elif len(rows):
            PHt, HPHt = self.process.innovation_terms(self.P, rows, self.x, self.t)
            res = kalman_update(
                self.x, self.P, PHt, HPHt, rows.innovation, rows.variance, joseph=cfg.update_form == "joseph",
                inverse_factor=self.process.inverse_factor_update,
            )  # fmt: skip
            nis, dof = res.nis + rows.nis_offset, rows.n_measurements
            self.process.normalise(self.x)
        self.log.t.append(self.t)
        self.log.nis.append(nis)
        self.log.dof.append(dof)
        self.log.camera.append(bool(frames))
        if cfg.track_residuals:
            self._track(markers, [(s.unit, s.acc, s.gyro) for s in imu_samples if s.unit in self._unit_index])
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

    def _track(self, markers: MarkerSet, imu: list) -> None:
        """Posterior tracking residuals (measured − predicted) per unit: paper Fig. 6.

        From the posterior's forward kinematics (an update is not small enough for its
        linearisation to give them): p and q of the seen (not held) central markers, a
        and Ω of every IMU sample.
        """
        q, v, a, b = self.process.joint_state(self.x, self.t)
        central = markers.select((markers.role == 0) & ~markers.held)
        pose_units = [self.units[i] for i in np.unique(central.unit)]
        poses, imus = self.predictor.evaluate(q, v, a, pose_units, [s[0] for s in imu], jacobians=False)
        for unit in pose_units:
            k, sel = poses[unit], central.unit == self._unit_index[unit]
            t = np.full((int(sel.sum()), 1), self.t)
            quat = central.quaternion[sel]
            dq = quat * np.where(quat @ k.quat < 0.0, -1.0, 1.0)[:, None] - k.quat
            self.residuals.setdefault(f"residual_p_{unit}", []).append(np.hstack([t, central.position[sel] - k.p]))
            self.residuals.setdefault(f"residual_q_{unit}", []).append(np.hstack([t, dq]))
        for unit, acc, gyro in imu:
            ui = self._unit_index[unit]
            pred = imus[unit]
            r = np.empty((2, 4))
            r[:, 0] = self.t
            r[0, 1:] = acc - pred.acc - b[3 * ui : 3 * ui + 3]
            r[1, 1:] = gyro - pred.gyro
            self.residuals.setdefault(f"residual_acc_{unit}", []).append(r[:1])
            self.residuals.setdefault(f"residual_gyro_{unit}", []).append(r[1:])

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
        return not (np.isfinite(self.x).all() and np.isfinite(np.diagonal(self.P)).all())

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
            "innovation_rms_by_kind": self.log.innovation_rms(),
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
            arr = np.concatenate(rows)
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
