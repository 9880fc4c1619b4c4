"""Where the online smoother's new node starts: the motion model for q, the IMU for the units.

A node's Python residuals are first linearised at this prediction
(:mod:`gaitsam.estimators.relinearization`), so it matters beyond the first guess: a
prediction on the wrong side of the straight knee can drag the estimate onto the mirror
branch of the inverse geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from gaitsam.conventions import N_DOF
from gaitsam.estimators.initial import standing_q
from gaitsam.estimators.problem import Problem
from gaitsam.estimators.streaming import StreamData
from gaitsam.factors import keys
from gaitsam.factors.priors import KNEE_INDICES


@dataclass
class NodeState:
    """What the stream keeps of one node: its estimate after the latest update."""

    t: float
    stamp: float
    q: np.ndarray
    v: np.ndarray
    poses: dict
    velocities: dict
    biases: dict


def first_q(problem: Problem, units: list[str], group) -> np.ndarray:
    """q of node 0: inverse geometry of the first frame's unit poses (paper Sec. II.D, x̂₀).

    ``group`` is the frame's marker rows as :meth:`StreamData.attach` returns them; None
    (no camera yet) gives the standing posture with the heels on the floor.
    """
    if group is None:
        return standing_q(problem.model)
    rows, usable, _ = group
    unit_poses = {}
    for r in usable:
        u = units[rows.unit[r]]
        if u not in unit_poses or rows.role[r] == "central":
            unit_poses[u] = rows.imu[r] @ np.linalg.inv(rows.unit_T_imu[r])
    return problem.model.inverse_geometry(unit_poses)


def predict_node(
    problem: Problem,
    data: StreamData,
    prev: NodeState | None,
    k: int,
    group,
    units: list[str],
    imu_units: list[str],
    knee_branch_margin_deg: float | None,
):
    """(q, q̇) and the units' NavStates and biases predicted for node k.

    Node 0 starts from its frame's inverse geometry at rest. A later node follows
    ``prev``: constant velocity for q (the motion model is white noise on acceleration),
    each IMU unit's preintegration from ``prev``'s NavState and bias, and the forward
    kinematics of the predicted q for a unit without IMU samples over the interval.
    """
    if k == 0:
        q = first_q(problem, units, group)
        v = np.zeros(N_DOF)
        fk = problem.node_values(0, q, v)
        poses = {u: fk[keys.X(u, 0)] for u in units}
        velocities = {u: np.zeros(3) for u in units}
        biases = {u: gtsam.imuBias.ConstantBias() for u in imu_units}
        return q, v, poses, velocities, biases
    dt = data.times[k] - prev.t
    q = prev.q + dt * prev.v
    v = prev.v.copy()
    if group is not None and data.covered_to > prev.t:
        # Frames were skipped since the previous node (a live loop catching up): over
        # that gap the motion model predicts nothing useful, so the new node starts
        # from its own frame's unit poses, as the first node does.
        q = first_q(problem, units, group)
        v = (q - prev.q) / dt if dt > 0 else np.zeros(N_DOF)
    if knee_branch_margin_deg is not None:
        # Pelvis and heel poses admit a hyperextended-knee branch, the mirror image of
        # the flexed one about the straight leg: keep the predicted knee flexed.
        guard = -np.deg2rad(knee_branch_margin_deg)
        crossed = KNEE_INDICES[q[KNEE_INDICES] > guard]
        q[crossed] = guard
        v[crossed] = np.minimum(v[crossed], 0.0)
    fk = None
    poses, velocities = {}, {}
    for u in units:
        pim = data.preintegrated(u, k - 1, prev.t, data.times[k]) if u in imu_units else None
        if pim is not None:
            state = pim.predict(gtsam.NavState(prev.poses[u], prev.velocities[u]), prev.biases[u])
            poses[u], velocities[u] = state.pose(), np.asarray(state.velocity())
        else:
            if fk is None:
                fk = problem.node_values(k, q, v)
            poses[u], velocities[u] = fk[keys.X(u, k)], np.asarray(fk[keys.W(u, k)])
    return q, v, poses, velocities, dict(prev.biases)
