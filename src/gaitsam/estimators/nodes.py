"""Where the factor graph has nodes: at camera frames, on a grid, and through outages.

Nodes are the times at which the graph holds the joint coordinates q, q̇ and every
unit's NavState.  By default they are the camera frames, each at its own timestamp,
and frames of different cameras closer than ``merge_tolerance_s`` share one node at
their mean time (:func:`node_table`); capture indices with no detection at all get a
node at a time interpolated from their neighbours.  With ``grid_hz`` the nodes are a
regular grid instead, and each observation goes to the nearest node.  Either way a
stretch without camera frames (an outage of any length, or a session without marker
observations at all) gets nodes every ``1 / outage_hz`` seconds over the IMU's span,
so that the IMU, the kinematic chain and the priors bridge it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaitsam.config import ConfigError, check_bool, check_positive_fields


@dataclass
class NodeConfig:
    """``[nodes]``: the node layout.

    Attributes
    ----------
    merge_tolerance_s
        Camera frames closer in time than this share one node, at their mean time:
        10 ms puts the two paper2021 cameras (4 ms apart) on one node per capture, 60
        nodes per second.  A node per camera frame (a tolerance under the camera
        offset, e.g. 0.002 s) doubles the nodes and the CPU for no accuracy once the c1
        prior is scaled with the node rate (3.55°, 4.24°, 2.41° against 3.39°, 3.97°,
        2.53° on seeds 1–3).  At least 1 ms: closer nodes make the IMU and motion-prior
        factors indeterminate.
    grid_hz
        0: nodes at the camera frames; > 0: a regular grid at this rate instead.
    outage_hz
        Node rate through stretches without camera frames, and of a session without
        marker observations.
    shift_observations
        Move each observation from its own time to its node's with the unit's twist
        (gyroscope and velocity) instead of letting it sit up to half the camera
        offset away.  Physically right, and cheap; on paper2021 seeds 1–3 it changed
        the mean RMSD by under 0.015°.
    """

    merge_tolerance_s: float = 0.010
    grid_hz: float = 0.0
    outage_hz: float = 60.0
    shift_observations: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.merge_tolerance_s, int | float) and self.merge_tolerance_s >= 0.001):
            raise ConfigError(f"nodes.merge_tolerance_s must be at least 0.001 s, got {self.merge_tolerance_s!r}")
        check_positive_fields(self, ("grid_hz",), "nodes.", allow_zero=True)
        check_positive_fields(self, ("outage_hz",), "nodes.")
        check_bool("nodes.shift_observations", self.shift_observations)


@dataclass
class NodeTable:
    """The graph's nodes.

    Attributes
    ----------
    t : (N,) array
        Node times on the camera clock (s).
    frame : (N,) int array
        Capture index of each node (−1 for a grid or outage node without one).
    rows : list of int arrays
        Rows of the marker table observed at each node (possibly empty).
    """

    t: np.ndarray
    frame: np.ndarray
    rows: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return self.t.size

    def rate_hz(self, default: float = 60.0) -> float:
        """Mean number of nodes per second (``default`` for a single node)."""
        span = float(self.t[-1] - self.t[0]) if self.t.size > 1 else 0.0
        return (self.t.size - 1) / span if span > 0 else default

    def period_s(self, default: float = 1.0 / 60.0) -> float:
        """Median node spacing."""
        return float(np.median(np.diff(self.t))) if self.t.size > 1 else default

    def index_range(self, t0: float, t1: float) -> tuple[int, int]:
        """Nodes ``[k0, k1)`` with ``t0 ≤ t < t1``."""
        return int(np.searchsorted(self.t, t0, side="left")), int(np.searchsorted(self.t, t1, side="left"))


def node_table(markers, config: NodeConfig | None = None, imu_span: tuple[float, float] | None = None) -> NodeTable:
    """The nodes of a session with marker observations ``markers`` (:class:`gaitsam.session.MarkerObservations`).

    ``imu_span`` (first and last IMU time on the camera clock) is the span of a
    session without marker observations.
    """
    config = config or NodeConfig()
    if len(markers) == 0:
        if imu_span is None or not imu_span[1] > imu_span[0]:
            raise ValueError(
                "the session has neither marker observations nor IMU samples spanning any time: nothing to estimate"
            )
        rate = config.grid_hz or config.outage_hz
        t = np.arange(imu_span[0], imu_span[1] + 0.5 / rate, 1.0 / rate)
        return NodeTable(t=t, frame=np.full(t.size, -1, dtype=np.int64), rows=[np.zeros(0, np.int64)] * t.size)
    table = _grid_nodes(markers, config.grid_hz) if config.grid_hz > 0 else _frame_nodes(markers, config)
    return _fill_outages(table, config.outage_hz)


def _frame_nodes(markers, config: NodeConfig) -> NodeTable:
    """A node per camera frame, frames of different cameras within the tolerance merged.

    One node per capture index at the cameras' mean time misplaced each observation
    by half the camera offset: on paper2021 (cameras 4 ms apart, up to 8 ms) that is a
    degree of heel rotation in swing; with the observations moved to their node's time
    (``shift_observations``) it is not.
    """
    frames, inverse = np.unique(markers.frame, return_inverse=True)
    t_seen = np.bincount(inverse, weights=markers.t) / np.bincount(inverse)
    all_frames = np.arange(frames[0], frames[-1] + 1)
    t_capture = np.interp(all_frames, frames, t_seen)
    if not np.all(np.diff(t_capture) > 0):
        bad = int(np.flatnonzero(np.diff(t_capture) <= 0)[0])
        raise ValueError(
            f"markers: capture {all_frames[bad + 1]} is not later than capture {all_frames[bad]}; "
            "frame indices must increase with time"
        )
    # Candidate nodes: one per (capture, camera) seen, one per capture index never seen.
    cameras, camera_index = np.unique(np.asarray(markers.camera).astype(str), return_inverse=True)
    events, event_of_row = np.unique(inverse * cameras.size + camera_index, return_inverse=True)
    t_event = np.bincount(event_of_row, weights=markers.t) / np.bincount(event_of_row)
    unseen = all_frames[~np.isin(all_frames, frames)]
    t_candidate = np.concatenate([t_event, t_capture[unseen - frames[0]]])
    frame_candidate = np.concatenate([frames[events // cameras.size], unseen])
    seen = np.arange(t_candidate.size) < events.size
    order = np.argsort(t_candidate, kind="stable")
    node_of_candidate = np.empty(t_candidate.size, dtype=np.int64)
    node = -1
    t_first = -np.inf
    for c in order:
        if t_candidate[c] - t_first > config.merge_tolerance_s:
            node += 1
            t_first = t_candidate[c]
        node_of_candidate[c] = node
    n = node + 1
    # A node's time: the mean of its frames' times (of its interpolated capture when none was seen).
    counts = np.bincount(node_of_candidate[seen], minlength=n)
    sums = np.bincount(node_of_candidate[seen], weights=t_candidate[seen], minlength=n)
    t = np.zeros(n)
    t[node_of_candidate[~seen]] = t_candidate[~seen]
    t = np.where(counts > 0, sums / np.maximum(counts, 1), t)
    first = np.full(n, -1, dtype=np.int64)
    for c in order[::-1]:
        first[node_of_candidate[c]] = c
    return NodeTable(t=t, frame=frame_candidate[first], rows=_rows_of(node_of_candidate[event_of_row], n))


def _grid_nodes(markers, rate_hz: float) -> NodeTable:
    """Nodes on a regular grid over the camera span; each observation at the nearest node."""
    t0, t1 = float(markers.t.min()), float(markers.t.max())
    t = t0 + np.arange(int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1) / rate_hz
    node_of_row = np.clip(np.rint((markers.t - t0) * rate_hz).astype(np.int64), 0, t.size - 1)
    return NodeTable(t=t, frame=np.full(t.size, -1, dtype=np.int64), rows=_rows_of(node_of_row, t.size))


def _rows_of(node_of_row: np.ndarray, n: int) -> list[np.ndarray]:
    order = np.argsort(node_of_row, kind="stable")
    splits = np.searchsorted(node_of_row[order], np.arange(n + 1))
    return [order[splits[i] : splits[i + 1]] for i in range(n)]


def _fill_outages(table: NodeTable, rate_hz: float) -> NodeTable:
    """Nodes every ``1 / rate_hz`` through gaps longer than 2.5 node periods."""
    if len(table) < 2:
        return table
    period = 1.0 / rate_hz
    gaps = np.flatnonzero(np.diff(table.t) > max(2.5 * table.period_s(), 1.5 * period))
    if gaps.size == 0:
        return table
    t, frame, rows = [table.t[: gaps[0] + 1]], [table.frame[: gaps[0] + 1]], list(table.rows[: gaps[0] + 1])
    for i, g in enumerate(gaps):
        a, b = table.t[g], table.t[g + 1]
        inner = a + period * np.arange(1, int(np.ceil((b - a) / period - 0.5)))
        t.append(inner)
        frame.append(np.full(inner.size, -1, dtype=np.int64))
        rows += [np.zeros(0, np.int64)] * inner.size
        end = gaps[i + 1] + 1 if i + 1 < gaps.size else len(table)
        t.append(table.t[g + 1 : end])
        frame.append(table.frame[g + 1 : end])
        rows += list(table.rows[g + 1 : end])
    return NodeTable(t=np.concatenate(t), frame=np.concatenate(frame), rows=rows)
