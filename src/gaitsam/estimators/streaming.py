"""A live stream's data as the problem's accessors: nodes as frames arrive, observations, IMU.

The online solvers (:mod:`gaitsam.estimators.incremental`) feed :class:`StreamData`
one measurement at a time; it keeps what the problem's families read offline from the
whole session (:class:`gaitsam.estimators.problem.OfflineData`):

- the node times, growing: a camera frame opens a node at its time unless it is
  within ``nodes.merge_tolerance_s`` of the newest node (its observations then join
  that node, moved to its time); where no frame comes for 2.5 node periods, nodes are
  opened every ``1 / nodes.outage_hz`` from the IMU's clock;
- each node's marker observations (one :class:`~gaitsam.factors.marker.MarkerRows`
  per camera frame), with the newest gyroscope sample of each unit;
- each unit's IMU samples, preintegrated between node times as they close
  (:class:`~gaitsam.factors.imu.StreamingPreintegrator`).

Times are on the camera clock: IMU samples are shifted by the session's
``imu_to_camera_offset``, as offline.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from gaitsam.factors.imu import StreamingPreintegrator
from gaitsam.factors.marker import MarkerGeometry, MarkerRows

NOMINAL_NODE_RATE_HZ = 60.0
"""Node rate assumed for a live session whose frames are not known in advance."""


class StreamData:
    """Nodes, observations and IMU of a stream, as they arrive.

    Parameters
    ----------
    session : gaitsam.session.SessionInput
        Its subject, cameras and clock offset; its marker table, when it has one (a
        replayed session), only sets the node rate of the c1 prior.
    config : SmootherConfig
    units, imu_units : sequences of str
    """

    def __init__(self, session, config, units, imu_units) -> None:
        self.config = config
        self.subject = session.subject
        self.units = tuple(units)
        self.imu_units = tuple(imu_units)
        self.cameras = dict(session.cameras or {})
        self.offset = float(session.imu_to_camera_offset or 0.0)
        self.noise = config.marker.noise()
        self.geometry = MarkerGeometry(session.subject.units, self.units)
        self.times: list[float] = []
        self.observations: list[list] = []
        self._params = config.imu.preintegration_params()
        self.preintegrators = {u: StreamingPreintegrator(self._params, config.imu.max_gap_s) for u in self.imu_units}
        # The last second of each unit's samples (t, acc, gyro), for the stance detector.
        self._recent = {u: deque(maxlen=64) for u in self.imu_units}
        self._closed: dict = {}
        self.covered_to = -np.inf  # latest frame skipped on purpose (OnlineSmootherStream.skip)
        self.imu_reached = {u: -np.inf for u in self.preintegrators}  # newest sample per unit, camera clock
        self.node_rate_hz = NOMINAL_NODE_RATE_HZ
        if len(session.markers):
            from gaitsam.estimators.nodes import node_table

            self.node_rate_hz = node_table(session.markers, config.nodes).rate_hz()
        self.outage_period = 1.0 / config.nodes.outage_hz
        self.outage_after = max(2.5 / self.node_rate_hz, 1.5 * self.outage_period)

    # ------------------------------------------------------------------ accessors (the problem's)
    def observations_at(self, k: int) -> list:
        return self.observations[k]

    def preintegrated(self, unit: str, k: int, t0: float, t1: float):
        """The unit's samples between nodes k and k+1 (closed when node k+1 opened)."""
        return self._closed.get((unit, k))

    def gyro_at(self, unit: str, t: float) -> np.ndarray:
        """The unit's gyroscope at ``t`` (camera clock), interpolated between the samples
        received (the newest one past them); NaN for a unit without samples."""
        return self._gyro_at(unit, np.array([t], dtype=float))[0]

    def _gyro_at(self, unit: str, t: np.ndarray) -> np.ndarray:
        """:meth:`gyro_at` at each of the times ``t`` (n,): (n, 3), one pass over the samples."""
        recent = self._recent.get(unit)
        if not recent:
            return np.full((t.size, 3), np.nan)
        times = np.array([r[0] for r in recent])
        gyro = np.array([r[2] for r in recent])
        return np.column_stack([np.interp(t, times, gyro[:, axis]) for axis in range(3)])

    def samples(self, unit: str, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """The unit's samples received in ``[t0, t1)`` (camera clock)."""
        rows = [(a, g) for t, a, g in self._recent.get(unit, ()) if t0 <= t < t1]
        if not rows:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.array([a for a, _ in rows]), np.array([g for _, g in rows])

    # ------------------------------------------------------------------ feeding
    def add_imu(self, sample) -> None:
        """One IMU sample (its own clock)."""
        integrator = self.preintegrators.get(sample.unit)
        if integrator is None:
            return
        t = float(sample.t) + self.offset
        integrator.add_sample(t, sample.acc, sample.gyro)
        self.imu_reached[sample.unit] = max(self.imu_reached[sample.unit], t)
        self._recent[sample.unit].append((t, np.asarray(sample.acc, dtype=float), np.asarray(sample.gyro, dtype=float)))

    def imu_covers(self, t: float) -> bool:
        """Every IMU unit has delivered samples up to ``t`` (camera clock), within one
        sample period: the interval to a node at ``t`` can be preintegrated."""
        return all(self.imu_reached[u] >= t - p.period for u, p in self.preintegrators.items())

    def frame_rows(self, frame) -> tuple | None:
        """The frame's observations of placed units as a :class:`MarkerRows`, or None."""
        obs = frame.observations
        if len(obs) == 0:
            return None
        # Per unit, not per row: the unit's recent samples are gathered once per frame.
        units = np.asarray(obs.unit).astype(str)
        t = np.asarray(obs.t, dtype=float)
        gyro = np.empty((len(obs), 3))
        for unit in dict.fromkeys(units):
            rows = units == unit
            gyro[rows] = self._gyro_at(unit, t[rows])
        rows = MarkerRows(obs, self.geometry, self.noise, self.cameras, gyro)
        usable = np.flatnonzero(rows.usable)
        return (rows, usable) if usable.size else None

    def open_node(self, t: float) -> int:
        """A new node at ``t``; the IMU intervals from the previous node close here."""
        k = len(self.times)
        if k > 0:
            for u, integrator in self.preintegrators.items():
                self._closed[(u, k - 1)] = integrator.close_interval(t)
        self.times.append(float(t))
        self.observations.append([])
        return k

    def start_interval(self, k: int, biases: dict) -> None:
        """Preintegrate from node k on with each unit's current bias estimate."""
        for u, integrator in self.preintegrators.items():
            integrator.reset(self.times[k], biases[u])
        for key in [key for key in self._closed if key[1] < k - 1]:
            del self._closed[key]

    def attach(self, k: int, rows: MarkerRows, usable: np.ndarray) -> tuple:
        """Observations ``usable`` of ``rows`` at node k; returns the group for the marker family."""
        group = (rows, usable, self.times[k] - rows.t[usable])
        self.observations[k].append(group)
        return group

    def forget(self, k: int) -> None:
        """Node k's observations are no longer needed (it left the window)."""
        self.observations[k] = []

    def outage_nodes_due(self, t: float, *, frame: bool = False) -> list[float]:
        """Times of the nodes to open before time ``t`` because no frame came for too long.

        The IMU's clock opens them once 2.5 node periods have passed without a frame (a
        late frame is not an outage); a frame closes the outage with nodes up to 1.5
        periods before it, as offline.
        """
        if not self.times:
            return []
        out, last = [], max(self.times[-1], self.covered_to)
        limit = 1.5 * self.outage_period if frame else self.outage_after
        while t - last > limit:
            last += self.outage_period
            out.append(last)
        return out
