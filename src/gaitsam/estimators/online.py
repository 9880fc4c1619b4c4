"""`OnlineSmootherStream`: the problem grown node by node and solved by iSAM2 as measurements arrive.

The streaming form of :class:`~gaitsam.estimators.incremental.Isam2Smoother` and
:class:`~gaitsam.estimators.incremental.FixedLagSmoother` (whose module says how the
problem reaches the solvers).  A camera frame opens a node (or joins the newest one,
:mod:`gaitsam.estimators.streaming`); the node is predicted from the previous one (the
motion model for q, each unit's IMU preintegration for its NavState), the families'
bundles for it are asked from the problem with that prediction, and one update adds
them; the Python residuals go through :class:`~gaitsam.estimators.relinearization.PythonFactors`.
The solver and its window are set up by :mod:`gaitsam.estimators.online_backend`, the
prediction by :mod:`gaitsam.estimators.online_prediction`.
"""

from __future__ import annotations

import time
from collections import deque

import gtsam
import numpy as np

from gaitsam.conventions import N_DOF
from gaitsam.estimators.base import ConfigError, Estimate, OnlineEstimator
from gaitsam.estimators.config import SmootherConfig
from gaitsam.estimators.online_backend import block_stamp, make_backend, smoother_lag
from gaitsam.estimators.online_prediction import NodeState, predict_node
from gaitsam.estimators.problem import Problem, session_units
from gaitsam.estimators.relinearization import PythonFactors
from gaitsam.estimators.streaming import StreamData
from gaitsam.factors import adapter, keys
from gaitsam.factors.stance import holds_pelvis_over_belt
from gaitsam.trajectory import Trajectory

IMU_WAIT_MARGIN_S = 0.02
"""How much longer than the IMU's known lag behind the cameras a frame waits for its samples (s)."""


class OnlineSmootherStream(OnlineEstimator):
    """The streaming form of :class:`Isam2Smoother` and :class:`FixedLagSmoother`.

    Feed it :class:`~gaitsam.session.ImuSample` and :class:`~gaitsam.session.CameraFrame`
    items in time order (``SessionInput.measurement_stream()``).  ``push`` returns the
    filtered estimate of a capture from the push that completes it (its last camera's
    frame, or the first later measurement when a camera is silent), None otherwise;
    smoothed estimates wait in :meth:`pop_smoothed`.

    Attributes
    ----------
    problem : Problem
        Built at the first node.
    filtered_, smoothed_ : list of Estimate
    timings_ : dict of str to list of float
        Per update: ``push`` wall time, and its ``build``, ``update``, ``read`` and
        ``relinearize`` parts (s).
    counts_ : dict
    """

    def __init__(self, config: SmootherConfig, session, *, fixed_lag: bool, method: str) -> None:
        self.config = config
        self.settings = config.online
        self.fixed_lag = fixed_lag
        self.method = method
        self.session = session
        self.units, self.imu_units = session_units(session, streaming=True)
        if not self.units:
            raise ConfigError(
                f"session {session.name!r} has no unit known to its subject ({sorted(session.subject.units)}); "
                "nothing to estimate"
            )
        self.data = StreamData(session, config, self.units, self.imu_units)
        self.problem: Problem | None = None
        self._relinearize_here = self.settings.python_factors == "relinearize"
        self._python = PythonFactors(
            self._relinearize_here, self.settings.relinearize_threshold, self.settings.relinearize_horizon_s
        )
        # No camera will send a marker: a live session without cameras, or a recorded one
        # (its IMU streams hold samples) without marker rows.  The graph then starts on the
        # first IMU sample, at the mean pose, instead of waiting for a frame.  A live header
        # with cameras has empty streams: it waits for the first frame.
        recorded = any(len(getattr(stream, "t", ())) for stream in (session.imu or {}).values())
        self._no_markers = len(session.markers) == 0 and (not session.cameras or recorded)
        held = holds_pelvis_over_belt(config.stance, session.belt_speed, self.units)
        self._backend = make_backend(
            config,
            relinearize_here=self._relinearize_here,
            unanchored=self._no_markers and not held,
            fixed_lag=fixed_lag,
        )
        self._merge_tolerance = config.nodes.merge_tolerance_s
        self._n_cameras = max(1, len(self.data.cameras))
        self._held: list[tuple] = []  # (t, camera, rows) of the capture waiting for its other cameras
        self._waiting: deque = deque()  # frames waiting for the IMU to reach their time
        self._wait_for_imu = bool(self.config.imu.enabled and self.imu_units)
        self._nodes: list[NodeState] = []
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._frames_since_check = 0
        self._horizon_checked = 0  # nodes before this one had their last check
        self._settled = 0  # nodes before this one keep only their time and estimate
        self._released = 0
        self._ready: list[Estimate] = []
        self._final: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.filtered_: list[Estimate] = []
        self.smoothed_: list[Estimate] = []
        self.timings_: dict[str, list[float]] = {k: [] for k in ("push", "build", "update", "read", "relinearize")}
        self.counts_ = {
            "marker_factors": 0,
            "imu_factors": 0,
            "imu_gaps": 0,
            "frames": 0,
            "newest_iterations": 0,
            "late_captures": 0,
        }

    # ------------------------------------------------------------------ streaming
    def push(self, measurement) -> Estimate | None:
        """Take one ``ImuSample`` or ``CameraFrame``; return the estimate it completed, if any.

        A camera frame is held until every camera of the session has delivered its frame
        of that capture, or until a later measurement shows that none will join it (a
        frame or an IMU sample more than ``nodes.merge_tolerance_s`` after it): the
        capture's frames then go into one update.  The push that completes a capture
        returns its filtered estimate; every other push returns None.
        """
        # Streams arrive in the order of their own clocks: when a measurement stamped t
        # arrives, every frame stamped before t has arrived, but the IMU samples only up to
        # t + offset on the camera clock.  With a negative offset the IMU lags the frames,
        # and a frame waits (``_waiting``) until the IMU has reached it, so that the
        # interval to its node is preintegrated from samples rather than held over.
        if hasattr(measurement, "observations"):
            if not self._wait_for_imu:
                return self._push_frame(measurement)
            self._waiting.append(measurement)
            return self._release_waiting(float(measurement.t))
        if hasattr(measurement, "acc") and hasattr(measurement, "gyro"):
            if self.config.imu.enabled:
                self.data.add_imu(measurement)
            t = float(measurement.t)
            estimate = self._release_waiting(t)
            if self._held and t - self._held[0][0] > self._merge_tolerance:
                estimate = self._flush() or estimate  # no frame of the held capture is still coming
            if not self._nodes and self._no_markers and measurement.unit in self.imu_units:
                self._new_node(t + self.data.offset, [])
            elif not self._held and not self._waiting:
                # An outage node needs the IMU up to its time, and no frame before it still
                # to come (a node must not open before a capture that is on its way).
                for t_outage in self.data.outage_nodes_due(t + min(self.data.offset, 0.0)):
                    self._new_node(t_outage, [])
            return estimate
        raise TypeError(
            f"push() takes an ImuSample or a CameraFrame of gaitsam.session, got {type(measurement).__name__}"
        )

    def skip(self, frame) -> None:
        """A camera frame that will not be pushed (a live loop behind the present drops it).

        Its time counts as covered by the cameras: no outage node is opened over it, so
        catching up costs nothing per skipped frame.  The next node follows the last one
        across the gap (IMU preintegration and the motion prior span it) and starts from
        its own frame's unit poses (:func:`~gaitsam.estimators.online_prediction.predict_node`).
        """
        self.data.covered_to = max(self.data.covered_to, float(frame.t))

    def _release_waiting(self, now: float) -> Estimate | None:
        """Push the waiting frames that the IMU now covers, or that waited past the IMU's lag
        (a silent unit must not stall the cameras); the newest estimate they completed."""
        estimate = None
        patience = max(0.0, -self.data.offset) + IMU_WAIT_MARGIN_S
        while self._waiting:
            t = float(self._waiting[0].t)
            if not (self.data.imu_covers(t) or now - t > patience):
                break
            estimate = self._push_frame(self._waiting.popleft()) or estimate
        return estimate

    def pop_smoothed(self) -> list[Estimate]:
        """The smoothed estimates released since the last call (oldest first)."""
        out, self._ready = self._ready, []
        return out

    def _push_frame(self, frame) -> Estimate | None:
        t = float(frame.t)
        estimate = None
        if self._held and t - self._held[0][0] > self._merge_tolerance:
            estimate = self._flush()  # no other frame of that capture is coming
        self._held.append((t, frame.camera, self.data.frame_rows(frame)))
        if len({camera for _, camera, _ in self._held}) >= self._n_cameras:
            estimate = self._flush()
        return estimate

    def _flush(self) -> Estimate | None:
        """The held frames of one capture, in one update: a new node, or more markers at the newest."""
        held, self._held = self._held, []
        t = held[0][0]
        rows = [r for _, _, r in held if r is not None]
        if not self._nodes and not rows:
            return None  # nothing to start from yet
        if self._nodes and t < self._nodes[-1].t - self._merge_tolerance:
            # Older than the newest node (its IMU interval is closed): a late capture,
            # counted and not estimated; nodes follow one another in time.
            self.counts_["late_captures"] += 1
            return None
        for t_outage in self.data.outage_nodes_due(t, frame=True):
            self._new_node(t_outage, [])
        if self._nodes and abs(t - self._nodes[-1].t) <= self._merge_tolerance:
            if not rows:
                return self._latest_filtered()
            return self._merge(len(self._nodes) - 1, rows)
        return self._new_node(t, rows)

    # ------------------------------------------------------------------ nodes
    def _new_node(self, t: float, rows: list) -> Estimate:
        start = time.perf_counter()
        data = self.data
        k = data.open_node(t)
        if self.problem is None:
            self.problem = Problem(
                self.config,
                self.session.subject,
                self.units,
                self.imu_units,
                data.cameras,
                data.times,
                data.observations_at,
                data.preintegrated,
                data.samples,
                self.session.belt_speed,
                node_rate_hz=data.node_rate_hz,
                origin_s=t,
            )
        groups = [data.attach(k, *r) for r in rows]
        q, v, poses, velocities, biases = predict_node(
            self.problem,
            data,
            self._nodes[-1] if self._nodes else None,
            k,
            groups[0] if groups else None,
            self.units,
            self.imu_units,
            self.settings.knee_branch_margin_deg,
        )
        # The context the families read: the current estimate and the new node's prediction.
        ctx = self._context()
        new_values = gtsam.Values()
        for key, value in self.problem.node_values(k, q, v).items():
            letter = chr(gtsam.Symbol(key).chr())
            if letter == "x":
                value = poses[keys.unit_of(key)]
            elif letter == "w":
                value = velocities[keys.unit_of(key)]
            new_values.insert(key, value)
        _insert_or_update(ctx, new_values)
        family_values = gtsam.Values()
        for key, value in self.problem.variables(k, ctx, first=k == 0).items():
            family_values.insert(key, value)
        _insert_or_update(ctx, family_values)
        new_values.insert(family_values)
        bundle = self.problem.node(k, ctx)
        if k > 0:
            bundle.extend(self.problem.transition(k - 1, ctx))
        else:
            bundle.extend(self.problem.anchor(0, ctx))
        self.counts_["imu_factors"] += sum(isinstance(f, gtsam.ImuFactor) for f in bundle.factors)
        if k > 0 and self.imu_units and not any(isinstance(f, gtsam.ImuFactor) for f in bundle.factors):
            self.counts_["imu_gaps"] += 1
        stamp = block_stamp(t, self.settings)
        self._nodes.append(NodeState(t, stamp, q, v, poses, velocities, biases))
        return self._update(k, bundle, ctx, new_values, start, new_node=True)

    def _merge(self, k: int, rows: list) -> Estimate:
        """Frames of a late camera at node k: their marker factors only."""
        start = time.perf_counter()
        ctx = self._context(k)
        bundle = adapter.Bundle()
        for r in rows:
            bundle.extend(self.problem.marker.group_factors(k, self.data.attach(k, *r), ctx))
        return self._update(k, bundle, ctx, gtsam.Values(), start, new_node=False)

    # ------------------------------------------------------------------ assembling and updating
    def _add(self, k: int, bundle: adapter.Bundle, ctx: gtsam.Values) -> None:
        for f in bundle.factors:
            self._pending_factors.add(f)
        if bundle.residuals:
            self._python.add(k, bundle.residuals, ctx, self._pending_factors)

    def _update(self, k, bundle, ctx, new_values, start, *, new_node: bool) -> Estimate:
        self._add(k, bundle, ctx)
        self.counts_["marker_factors"] += sum(isinstance(f, gtsam.PriorFactorPose3) for f in bundle.factors)
        built = time.perf_counter()
        graph, removals = self._pending_factors, list(self._python.removals)
        self._pending_factors = gtsam.NonlinearFactorGraph()
        node = self._nodes[k]
        stamps = None
        if self.fixed_lag:
            # Every variable the node's new factors touch lives as long as this node (the
            # swapped linearisations of older nodes keep their variables' stamps).
            stamps = {}
            for f in bundle.factors:
                for key in f.keys():
                    stamps[key] = node.stamp
            for r in bundle.residuals:
                for key in r.keys:
                    stamps[key] = node.stamp
            self._record_leaving(k, node.stamp)
        self._solve(graph, new_values, stamps, removals)
        if new_node:
            self._iterate_newest(k)
        updated = time.perf_counter()
        estimate = self._read(k, new_node)
        read = time.perf_counter()
        self._settle()
        self._check_relinearization(k)
        done = time.perf_counter()
        self._release_smoothed(self._nodes[k].t)
        estimate.latency_s = done - start
        self.filtered_.append(estimate)
        self.counts_["frames"] += 1
        for name, value in (
            ("push", done - start),
            ("build", built - start),
            ("update", updated - built),
            ("read", read - updated),
            ("relinearize", done - read),
        ):
            self.timings_[name].append(value)
        return estimate

    def _iterate_newest(self, k: int) -> None:
        """More Gauss-Newton steps on the newest node alone, before its filtered estimate is read.

        A new node's Python residuals are linearised at its prediction; when the update
        moves it further than ``online.newest_threshold``, they are linearised again at
        the update's estimate and solved once more (``online.newest_iterations`` in all).
        Only the newest node's factors change, but the back-substitution that follows
        spans the window: each extra step costs about as much as the update.
        """
        if not self._relinearize_here:
            return
        node = self._nodes[k]
        for _ in range(self.settings.newest_iterations - 1):
            self._python.swap_stale(
                [k],
                self._q_estimate,
                self._point_of,
                self._pending_factors,
                threshold=self.settings.newest_threshold,
            )
            if not self._python.removals:
                return
            graph, removals = self._pending_factors, list(self._python.removals)
            self._pending_factors = gtsam.NonlinearFactorGraph()
            self.counts_["newest_iterations"] += 1
            stamps = None
            if self.fixed_lag:
                stamps = {key: node.stamp for i in range(graph.size()) for key in graph.at(i).keys()}
            self._solve(graph, gtsam.Values(), stamps, removals)

    def _solve(self, graph, values, stamps: dict | None, removals: list[int]) -> None:
        """One backend update (``stamps``: the fixed-lag smoother's variable times); the
        Python factors learn the indices GTSAM gave their linearisations."""
        if stamps is not None:
            self._backend.update(graph, values, stamps, removals)
            result = self._backend.getISAM2Result()
        else:
            result = self._backend.update(graph, values, removals)
        self._python.updated(list(result.getNewFactorsIndices()))

    def _q_estimate(self, j: int) -> np.ndarray:
        return self._backend.calculateEstimateVector(keys.Q(j))

    def _context(self, k: int | None = None) -> gtsam.Values:
        """The current estimate of what node k's (default: the newest node's) factors touch.

        Only these keys (:meth:`_estimates`): the whole window's estimate costs
        milliseconds, and grows with iSAM2's history.
        """
        if not self._nodes:
            return gtsam.Values()
        k = len(self._nodes) - 1 if k is None else k
        return self._estimates(self._node_keys(k))

    def _estimates(self, wanted) -> gtsam.Values:
        """The current estimate of the variables ``wanted``, in three C++ calls.

        The same values as one ``calculateEstimate<T>(key)`` per key (iSAM2 retracts its
        linearisation point by its delta either way), without pybind11's overload
        resolution of ``Values.insert``, which costs 23 µs for a pose and 120 µs for a
        bias (the last overloads tried): about 1 ms per node read key by key.
        """
        be = self._backend
        return be.getLinearizationPoint().extract(list(dict.fromkeys(wanted))).retract(be.getDelta())

    def _estimate_of(self, key: int):
        """The current estimate of one variable, read by its type's accessor."""
        letter = keys.VALUE_TYPES[chr(gtsam.Symbol(key).chr())]
        return getattr(self._backend, "calculateEstimate" + letter)(key)

    def _node_keys(self, k: int) -> list[int]:
        out = [keys.Q(k), keys.V(k)]
        for u in self.units:
            out += [keys.X(u, k), keys.W(u, k)]
        problem = self.problem
        if problem.imu is not None:
            out += [problem.imu.bias_key(u, k) for u in self.imu_units]
        if problem.fourier is not None:
            j, _ = problem.fourier.slot(k)
            out += [keys.P(k), keys.C(j), keys.C(j + 1)]
        for family in (problem.bracelet, problem.camera):
            if family is not None:
                out += [family.poses.key(name, k) for name in family.poses.calibrated]
        return out

    def _read(self, k: int, new_node: bool) -> Estimate:
        """The filtered estimate of node k, and node k's NavStates for the next prediction."""
        be = self._backend
        est = self._context(k)
        node = self._nodes[k]
        node.q, node.v = est.atVector(keys.Q(k)), est.atVector(keys.V(k))
        for u in self.units:
            node.poses[u] = est.atPose3(keys.X(u, k))
            node.velocities[u] = est.atVector(keys.W(u, k))
        if self.problem.imu is not None:
            for u in self.imu_units:
                node.biases[u] = est.atConstantBias(self.problem.imu.bias_key(u, k))
        if new_node:
            self.data.start_interval(k, node.biases)
        q_std = None
        if self.settings.filtered_std:
            q_std = np.sqrt(np.clip(np.diag(be.marginalCovariance(keys.Q(k))), 0.0, None))
        return Estimate(t=node.t, q=node.q, v=node.v, q_std=q_std, smoothed=False)

    def _latest_filtered(self) -> Estimate | None:
        return self.filtered_[-1] if self.filtered_ else None

    # ------------------------------------------------------------------ relinearisation
    def _check_relinearization(self, k: int) -> None:
        """Linearise again, for the next update, the residuals of nodes whose q moved."""
        if not self._relinearize_here:
            return
        self._frames_since_check += 1
        if self._frames_since_check < self.settings.relinearize_skip:
            return
        self._frames_since_check = 0
        horizon = self._nodes[k].t - self.settings.relinearize_horizon_s
        # A node whose block may leave the window in the next update keeps its factors.
        leaving = (
            block_stamp(self._nodes[k].t + 0.1, self.settings) - smoother_lag(self.settings)
            if self.fixed_lag
            else -np.inf
        )
        recent, last_check = [], []
        for j in range(k, -1, -1):
            node = self._nodes[j]
            if j in self._final or node.stamp < leaving or (node.t < horizon and j < self._horizon_checked):
                break
            (recent if node.t >= horizon else last_check).append(j)
        # Inside the horizon a node is linearised again when it moved by more than the
        # coarse ``relinearize_recent_threshold``; as it leaves the horizon, once more
        # by the fine ``relinearize_threshold``, so that what it ends with is linearised
        # as finely as if every step had used the fine threshold.
        self._python.swap_stale(
            recent, self._q_estimate, self._point_of, self._pending_factors, self.settings.relinearize_recent_threshold
        )
        self._python.swap_stale(last_check, self._q_estimate, self._point_of, self._pending_factors)
        if last_check:
            self._horizon_checked = last_check[0] + 1

    def _settle(self) -> None:
        """Drop what the stream keeps of nodes that had their last check in an earlier update.

        Such a node's residuals are never linearised again and no frame joins it (frames
        merge into the newest node only), so its marker rows, NavStates and tracked
        residuals (about 90 kB a node with their arrays) are of no further use.  Without
        this the full-history iSAM2 kept them for every node of the trial; the fixed-lag
        smoother dropped them only as the node left its window.
        """
        last = min(self._horizon_checked, len(self._nodes) - 2)
        for j in range(self._settled, last):
            self._python.forget(j)
            self._forget(j)
        self._settled = max(self._settled, last)

    def _point_of(self, residuals) -> gtsam.Values:
        return self._estimates(key for r in residuals for key in r.keys)

    # ------------------------------------------------------------------ fixed lag
    def _record_leaving(self, k: int, stamp: float) -> None:
        """Nodes whose block leaves the window in this update: keep their last estimate."""
        cutoff = stamp - smoother_lag(self.settings)
        for j in range(len(self._final), len(self._nodes)):
            if self._nodes[j].stamp >= cutoff or j == k:
                break
            self._final[j] = self._read_qv(j)
            self._python.forget(j)
            self._forget(j)
            if j >= self._released:
                self._release(j, *self._final[j])

    def _forget(self, j: int) -> None:
        """Node j is settled or left the window: drop its marker rows and NavStates (about
        40 kB a node), so that a long live session's memory stays flat; its time and
        estimate stay."""
        self.data.forget(j)
        node = self._nodes[j]
        node.poses, node.velocities, node.biases = {}, {}, {}

    # ------------------------------------------------------------------ estimates
    def _release_smoothed(self, t_now: float) -> None:
        lag = self.settings.smoothed_lag_s
        while self._released < len(self._nodes) and self._nodes[self._released].t <= t_now - lag + 1e-9:
            j = self._released
            self._release(j, *self._read_qv(j))

    def _read_qv(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        be = self._backend
        return be.calculateEstimateVector(keys.Q(j)), be.calculateEstimateVector(keys.V(j))

    def _release(self, j: int, q: np.ndarray, v: np.ndarray) -> None:
        estimate = Estimate(t=self._nodes[j].t, q=q, v=v, smoothed=True)
        self._ready.append(estimate)
        self.smoothed_.append(estimate)
        self._released = j + 1

    def finish(self) -> Trajectory:
        """The trajectory so far: iSAM2's full smoothed solution, or the fixed-lag estimates."""
        while self._waiting:
            self._push_frame(self._waiting.popleft())
        if self._held:
            self._flush()
        n = len(self._nodes)
        if n == 0:
            raise ValueError("no camera frame with a marker of a known unit was pushed; nothing was estimated")
        Qs = np.empty((n, N_DOF))
        Vs = np.empty((n, N_DOF))
        current = self._backend.calculateEstimate() if self.fixed_lag else self._backend.calculateBestEstimate()
        for j in range(n):
            if j in self._final:
                Qs[j], Vs[j] = self._final[j]
            else:
                Qs[j], Vs[j] = current.atVector(keys.Q(j)), current.atVector(keys.V(j))
        t = np.array([node.t for node in self._nodes])
        filtered = {e.t: e.q for e in self.filtered_}  # a merged frame overwrites its node's estimate
        q_filtered = np.array([filtered.get(node.t, Qs[j]) for j, node in enumerate(self._nodes)])
        push_ms = 1e3 * np.asarray(self.timings_["push"])
        diagnostics = {
            "q_filtered": q_filtered,
            "push_s": np.asarray(self.timings_["push"]),
            "update_s": np.asarray(self.timings_["update"]),
            "push_ms_p50": float(np.percentile(push_ms, 50)),
            "push_ms_p95": float(np.percentile(push_ms, 95)),
            "push_ms_p99": float(np.percentile(push_ms, 99)),
            "smoothed_lag_s": self.settings.smoothed_lag_s,
            "fixed_lag_s": smoother_lag(self.settings) if self.fixed_lag else None,
            "flips_resolved": self.problem.marker.flips_resolved,
            "nodes": n,
            "relinearized_nodes": self._python.relinearized,
            **self.counts_,
        }
        return Trajectory(t=t, q=Qs, v=Vs, method=self.method, diagnostics=diagnostics)


def _insert_or_update(values: gtsam.Values, new: gtsam.Values) -> None:
    values.insert_or_assign(new)  # one C++ call: no per-key overload resolution
