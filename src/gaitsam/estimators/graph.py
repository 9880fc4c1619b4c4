"""Building the factor graph and its initial values for a time window of a Session.

One :class:`GraphBuilder` per session serves the batch smoother (whole windows,
:meth:`GraphBuilder.build`) and the online estimators (node by node:
:meth:`GraphBuilder.node_factors`, :meth:`GraphBuilder.transition_factors`,
:meth:`GraphBuilder.anchor_factors`, :meth:`GraphBuilder.node_values`).

Nodes are the camera frames, each at its own timestamp (frames of different cameras
closer than ``SmootherConfig.node_merge_tolerance_s`` share one, :func:`node_table`);
capture indices with no detection at all get a node at a time interpolated from their
neighbours, so the trajectory has no holes.
IMU samples are shifted onto the camera clock by ``session.imu_to_camera_offset``
when it is known and preintegrated between node times (:mod:`gaitsam.factors.imu`).

Initial values come from inverse geometry (paper Sec. II.D, x̂₀) of the unit poses
that the markers imply, warm-started node to node, with velocities from central
differences; among several observations of a unit the one closest to the previous
node's prediction is used, so an ArUco flip does not derail the start.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from gaitsam.conventions import (
    C1_VARIANCES_18,
    COORDINATE_INDEX,
    GRAVITY,
    N_DOF,
    THETA_M,
    TRANSLATION_INDICES,
    UNIT_NAMES,
    pose_from_position_quat,
)
from gaitsam.factors import fourier, imu, keys, kinematic, marker, priors
from gaitsam.model import LowerLimbModel

_LOCAL = pin.ReferenceFrame.LOCAL
_PIN_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])
_KNEES = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])


@dataclass
class NodeTable:
    """The graph's nodes: one per camera frame (frames of different cameras within a
    tolerance merged, :func:`node_table`).

    Attributes
    ----------
    t : (N,) array
        Node times on the camera clock (s).
    frame : (N,) int array
        Capture index of each node (two cameras' frames of one capture can be two nodes).
    rows : list of int arrays
        Rows of ``session.markers`` observed at each node (possibly empty).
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

    def index_range(self, t0: float, t1: float) -> tuple[int, int]:
        """Nodes ``[k0, k1)`` with ``t0 ≤ t < t1``."""
        return int(np.searchsorted(self.t, t0, side="left")), int(np.searchsorted(self.t, t1, side="left"))


def node_table(markers, merge_tolerance_s: float = 0.002) -> NodeTable:
    """Nodes at the camera frames of ``markers`` (a :class:`gaitsam.session.MarkerObservations`).

    Every camera's frame gets a node at its own timestamp; frames of different cameras
    closer than ``merge_tolerance_s`` to a node's first frame share that node, at their
    mean time.  One node per capture index, at the cameras' mean time, misplaced each
    observation by half the camera offset: on paper2021 (cameras 4 ms apart, up to
    8 ms) that is a degree of heel rotation in swing, and it left the batch smoother
    0.35° of mean RMSD behind the 1 s fixed-lag smoother on seed 1 (3.41° vs 3.07°;
    3.15° with a node per frame), which already gave every frame its own node.  Capture indices with no detection at all
    get a node at a time interpolated from their neighbours, so the trajectory has no
    holes.
    """
    if len(markers) == 0:
        raise ValueError("the session has no marker observations: the smoother needs camera frames for its nodes")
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
        if t_candidate[c] - t_first > merge_tolerance_s:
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
    node_of_row = node_of_candidate[event_of_row]
    row_order = np.argsort(node_of_row, kind="stable")
    splits = np.searchsorted(node_of_row[row_order], np.arange(n + 1))
    rows = [row_order[splits[i] : splits[i + 1]] for i in range(n)]
    return NodeTable(t=t, frame=frame_candidate[first], rows=rows)


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3])


def _pose_distance(A: np.ndarray, B: np.ndarray, position_scale: float = 0.05) -> float:
    """Rotation angle (rad) plus translation in units of ``position_scale`` rad per 5 cm."""
    dR = A[:3, :3].T @ B[:3, :3]
    angle = np.arccos(np.clip(0.5 * (np.trace(dR) - 1.0), -1.0, 1.0))
    return float(angle + np.linalg.norm(A[:3, 3] - B[:3, 3]) / position_scale)


def _pose_distances(T: np.ndarray) -> np.ndarray:
    """:func:`_pose_distance` between every pair of the poses ``T`` (n, 4, 4): (n, n)."""
    trace = np.einsum("aji,bji->ab", T[:, :3, :3], T[:, :3, :3])
    angle = np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0))
    return angle + np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=2) / 0.05


@dataclass
class Window:
    """One solved-for stretch of the trial: nodes ``[k0, k1)``, graph and initial values."""

    k0: int
    k1: int
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    fourier_nodes: np.ndarray | None = None
    links: kinematic.KinematicLinkBatch | None = None
    """The kinematic links when they are not in ``graph`` (``build(..., batched_links=True)``)."""


class GraphBuilder:
    """Factors and initial values of gaitsam's smoother for one session.

    Parameters
    ----------
    session : gaitsam.session.Session
        Only its subject, IMU streams, marker observations, camera poses and clock
        offset are read (never its truth).
    config : SmootherConfig
    model : LowerLimbModel, optional
        Built from ``session.subject`` when omitted.

    Attributes
    ----------
    nodes : NodeTable
    units : tuple of str
        Units with a subject placement, in :data:`UNIT_NAMES` order.
    flips_resolved_ : int
        Observations whose IPPE alternative replaced the main solution.
    """

    def __init__(self, session, config, model: LowerLimbModel | None = None) -> None:
        self.session = session
        self.config = config
        self.model = model if model is not None else LowerLimbModel(session.subject)
        self.units = tuple(u for u in UNIT_NAMES if u in session.subject.units)
        self.nodes = node_table(session.markers, config.node_merge_tolerance_s)
        markers = session.markers
        self._obs_unit = markers.unit
        self._obs_role = markers.role
        self._obs_camera = markers.camera
        self._obs_pose = markers.poses()
        has_alt = np.all(np.isfinite(markers.alt_position), axis=1) & np.all(
            np.isfinite(markers.alt_quaternion), axis=1
        )
        self._obs_alt = np.full_like(self._obs_pose, np.nan)
        if np.any(has_alt):
            self._obs_alt[has_alt] = pose_from_position_quat(
                markers.alt_position[has_alt], markers.alt_quaternion[has_alt]
            )
        self._obs_reproj = markers.reproj_error
        cameras = getattr(session, "cameras", {}) or {}
        camera_position = np.full((len(markers), 3), np.nan)
        for name, w_T_camera in cameras.items():
            if w_T_camera is not None:
                camera_position[markers.camera == name] = np.asarray(w_T_camera)[:3, 3]
        sigmas = (np.deg2rad(config.marker_rotation_sigma_deg), config.marker_position_sigma_m)
        options = dict(
            reference_reproj_error=config.marker_reference_reproj_px, depth_factor=config.marker_depth_factor
        )
        self._obs_cov = marker.marker_covariances(*sigmas, self._obs_reproj, self._obs_pose, camera_position, **options)
        alt_pose = np.where(np.isfinite(self._obs_alt), self._obs_alt, self._obs_pose)
        alt_reproj = np.where(np.isfinite(markers.alt_reproj_error), markers.alt_reproj_error, self._obs_reproj)
        self._obs_cov_alt = marker.marker_covariances(*sigmas, alt_reproj, alt_pose, camera_position, **options)
        self._v_T_imu = {u: np.asarray(session.subject.units[u].unit_T_imu, dtype=float) for u in self.units}
        self._v_T_m = {
            (u, role): np.asarray(session.subject.units[u].unit_T_marker(role), dtype=float)
            for u in self.units
            for role in ("central", "left", "right")
        }
        self._imu_T_m = {(u, role): np.linalg.inv(self._v_T_imu[u]) @ T for (u, role), T in self._v_T_m.items()}
        # w_T_imu implied by every observation (main and IPPE alternative), computed once.
        self._obs_imu = np.full_like(self._obs_pose, np.nan)
        self._obs_imu_alt = np.full_like(self._obs_pose, np.nan)
        for (u, role), imu_T_m in self._imu_T_m.items():
            rows = (self._obs_unit == u) & (self._obs_role == role)
            m_T_imu = np.linalg.inv(imu_T_m)
            self._obs_imu[rows] = self._obs_pose[rows] @ m_T_imu
            self._obs_imu_alt[rows] = self._obs_alt[rows] @ m_T_imu
        # Per observation row: unit position in ``units`` (−1: no placement), imu_T_m, the
        # information of both solutions' covariances and their IMU-frame (adjoint) forms,
        # so that flips and marker factors of a whole window are computed at once.
        unit_position = {u: i for i, u in enumerate(self.units)}
        self._obs_unit_index = np.array([unit_position.get(str(u), -1) for u in self._obs_unit], dtype=np.int64)
        self._obs_imu_T_m = np.full_like(self._obs_pose, np.nan)
        for (u, role), imu_T_m in self._imu_T_m.items():
            self._obs_imu_T_m[(self._obs_unit == u) & (self._obs_role == role)] = imu_T_m
        self._obs_info = np.linalg.inv(self._obs_cov) if len(markers) else self._obs_cov.copy()
        known = self._obs_unit_index >= 0
        adjoint = np.zeros_like(self._obs_cov)
        adjoint[known] = marker.pose_adjoints(self._obs_imu_T_m[known])
        self._obs_cov_imu = adjoint @ self._obs_cov @ np.swapaxes(adjoint, 1, 2)
        self._obs_cov_imu_alt = adjoint @ self._obs_cov_alt @ np.swapaxes(adjoint, 1, 2)
        offset = float(session.imu_to_camera_offset or 0.0)
        self.imu_units = tuple(u for u in self.units if u in session.imu and len(session.imu[u]) > 1)
        # How far each observation is from its node's time (merged camera frames), and
        # the gyroscope at the observation (IMU frame, camera clock), to move it there.
        node_of_obs = np.full(len(markers), -1, dtype=np.int64)
        for k, rows in enumerate(self.nodes.rows):
            node_of_obs[rows] = k
        self._obs_node_dt = np.where(node_of_obs >= 0, self.nodes.t[node_of_obs] - markers.t, 0.0)
        self._obs_gyro = np.full((len(markers), 3), np.nan)
        for u in self.imu_units:
            rows = self._obs_unit == u
            stream = session.imu[u]
            t_cam = stream.t + offset
            for axis in range(3):
                self._obs_gyro[rows, axis] = np.interp(markers.t[rows], t_cam, stream.gyro[:, axis])
        self._imu = {
            u: imu.ImuSegments(
                session.imu[u].t + offset, session.imu[u].acc, session.imu[u].gyro, max_gap=config.imu_max_gap_s
            )
            for u in self.imu_units
        }
        self.imu_noise = imu.ImuNoise(
            acc_noise_density=config.acc_noise_density,
            gyro_noise_density=config.gyro_noise_density,
            acc_bias_random_walk=config.acc_bias_random_walk,
            gyro_bias_random_walk=config.gyro_bias_random_walk,
            integration_sigma=config.integration_sigma,
        )
        self.imu_params = imu.preintegration_params(self.imu_noise)
        self.link_sigmas = kinematic.LinkSigmas(
            rotation=np.deg2rad(config.link_rotation_sigma_deg),
            position=config.link_position_sigma_m,
            velocity=config.link_velocity_sigma_mps,
        )
        self.node_rate_hz = self.nodes.rate_hz()
        c1 = priors.mean_angle_sigmas(
            np.deg2rad(config.mean_angle_sigma_deg),
            config.mean_angle_relative_variances,
            self.node_rate_hz,
            config.mean_angle_rate_hz,
        )
        self.mean_angle_sigmas = np.where(np.isfinite(C1_VARIANCES_18), c1, np.inf)
        density = np.full(N_DOF, config.motion_angular_density)
        density[TRANSLATION_INDICES] = config.motion_translation_density
        self.motion_density = density
        self.flips_resolved_ = 0

    # ------------------------------------------------------------------ observations
    def unit_observations(self, k: int) -> dict[str, list[int]]:
        """Rows of ``session.markers`` seen at node k, per unit."""
        out: dict[str, list[int]] = {}
        for r in self.nodes.rows[k]:
            u = str(self._obs_unit[r])
            if u in self.units:
                out.setdefault(u, []).append(int(r))
        return out

    def observation_covariance(self, r: int, w_T_marker: np.ndarray) -> np.ndarray:
        """6×6 marker-frame covariance of observation row ``r`` (quality-scaled)."""
        cfg = self.config
        cameras = getattr(self.session, "cameras", {}) or {}
        w_T_camera = cameras.get(str(self._obs_camera[r]))
        return marker.marker_sigmas(
            np.deg2rad(cfg.marker_rotation_sigma_deg),
            cfg.marker_position_sigma_m,
            reproj_error=float(self._obs_reproj[r]),
            reference_reproj_error=cfg.marker_reference_reproj_px,
            w_T_camera=None if w_T_camera is None else np.asarray(w_T_camera),
            w_T_marker=w_T_marker,
            depth_factor=cfg.marker_depth_factor,
        )

    def imu_pose_candidates(self, r: int) -> list[np.ndarray]:
        """``w_T_imu`` implied by observation ``r``: main solution, then the IPPE alternative."""
        out = [self._obs_imu[r]]
        if np.all(np.isfinite(self._obs_alt[r])):
            out.append(self._obs_imu_alt[r])
        return out

    # ------------------------------------------------------------------ initial values
    def initial_trajectory(self, k0: int, k1: int, q_start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """q and q̇ (n, 18) for nodes ``[k0, k1)`` from warm-started inverse geometry."""
        n = k1 - k0
        Q = np.empty((n, N_DOF))
        seen = np.zeros(n, dtype=bool)
        q_prev = None if q_start is None else np.asarray(q_start, dtype=float)
        for i, k in enumerate(range(k0, k1)):
            obs = self.unit_observations(k)
            if not obs:
                Q[i] = q_prev if q_prev is not None else THETA_M
                continue
            poses = {u: self._consensus_pose(u, rows, q_prev) for u, rows in obs.items()}
            if q_prev is None:
                unit_poses = {u: T @ np.linalg.inv(self._v_T_imu[u]) for u, T in poses.items()}
                q_prev = self.model.inverse_geometry(unit_poses)
            q_prev = self.fast_inverse_geometry(poses, q_prev)
            Q[i] = q_prev
            seen[i] = True
        if np.any(seen) and not np.all(seen):
            # Before the first seen node, hold the first estimate.
            first = int(np.argmax(seen))
            Q[:first] = Q[first]
        return smooth_trajectory(self.nodes.t[k0:k1], Q)

    def _consensus_pose(self, unit: str, rows: list[int], q_prev: np.ndarray | None) -> np.ndarray:
        """One ``w_T_imu`` for a unit from all its observations at a node, robust to flips.

        With three or more observations, the medoid of their main solutions (a flipped
        marker disagrees with the others); with fewer, the main solution closest to
        the previous node's prediction, or its IPPE alternative when that is far
        closer (the rule of :func:`gaitsam.factors.marker.choose_ippe_solution`).
        """
        mains = self._obs_imu[rows]
        if len(rows) >= 3 or q_prev is None:
            return mains[int(np.argmin(_pose_distances(mains).sum(axis=1)))]
        predicted = self.model.frame_pose(q_prev, f"{unit}_imu")
        best, best_d = mains[0], np.inf
        for r in rows:
            main, *alt = self.imu_pose_candidates(r)
            d = _pose_distance(main, predicted)
            if alt and d > 0.2 and 4.0 * _pose_distance(alt[0], predicted) < d:
                main, d = alt[0], _pose_distance(alt[0], predicted)
            if d < best_d:
                best, best_d = main, d
        return best

    def fast_inverse_geometry(
        self,
        imu_poses: dict[str, np.ndarray],
        q0: np.ndarray,
        iterations: int = 8,
        tolerance: float = 1e-8,
        step_tolerance: float = 1e-6,
    ):
        """Warm-started Levenberg–Marquardt inverse geometry on the units' IMU-frame poses.

        The cost of :meth:`LowerLimbModel.inverse_geometry` (pose residuals, a weak c1
        pull, the knee limit), solved in a few damped steps from the previous node's
        solution: 0.1–0.3 ms instead of 1–2 ms for a cold scipy solve.  The leg
        chains are ill-conditioned near knee extension, hence the damping and the
        cost check on every step.  It stops when a step gains less than ``tolerance``
        of the cost or moves no coordinate by ``step_tolerance`` (rad or m): tighter
        settings moved the initial trajectory by under 0.001° on paper2021, which the
        smoothing of :func:`smooth_trajectory` and the solve then erase, at 40 % more
        FK passes.
        """
        from scipy.linalg.lapack import dgesv

        mdl, data = self.model.model, self.model.data
        perm, back = self.model._pin_from_gaitsam, self.model._gaitsam_from_pin
        w = np.concatenate([np.full(3, 1.0 / np.deg2rad(1.0)), np.full(3, 1.0 / 0.003)])
        prior_w = 1.0 / np.deg2rad(30.0)
        limit_w = 1.0 / np.deg2rad(1.0)
        knee_limit = np.deg2rad(self.config.knee_limit_deg)
        units = [(self.model.frame_id(f"{u}_imu"), _pose3(T)) for u, T in imu_poses.items()]
        m = 6 * len(units)
        # Rows: the units' weighted pose errors, the c1 pull on the 12 leg joints, the
        # two knee hinges; the c1 block of the Jacobian is constant.
        A_template = np.zeros((m + 14, N_DOF))
        A_template[m + np.arange(12), np.arange(6, 18)] = prior_w
        knee_rows = m + 12 + np.arange(2)

        def residual(q: np.ndarray):
            pin.computeJointJacobians(mdl, data, q[perm])
            r = np.empty(m + 14)
            A = A_template.copy()
            for i, (fid, Z) in enumerate(units):
                oMf = pin.updateFramePlacement(mdl, data, fid)
                H = np.zeros((6, 6), order="F")
                e = gtsam.Pose3.Logmap(Z.between(gtsam.Pose3(gtsam.Rot3(oMf.rotation), oMf.translation)), H)
                r[6 * i : 6 * i + 6] = w * e
                J = pin.getFrameJacobian(mdl, data, fid, _LOCAL)[_PIN_TO_GTSAM][:, back]
                A[6 * i : 6 * i + 6] = (w[:, None] * H) @ J
            r[m : m + 12] = prior_w * (q[6:] - THETA_M[6:])
            over = q[_KNEES] - knee_limit
            r[m + 12 :] = np.maximum(over, 0.0) * limit_w
            A[knee_rows, _KNEES] = np.where(over > 0, limit_w, 0.0)
            return r, A

        q = np.asarray(q0, dtype=float).copy()
        r, A = residual(q)
        cost = float(r @ r)
        lam = 1e-4
        for _ in range(iterations):
            g, H = A.T @ r, A.T @ A
            while True:
                # LAPACK's gesv as numpy.linalg.solve uses, without its per-call overhead (~15 µs).
                _, _, dq, info = dgesv(H + lam * (np.diag(np.diag(H)) + 1e-9 * np.eye(N_DOF)), -g)
                if info != 0:
                    raise np.linalg.LinAlgError("singular inverse-geometry step")
                # The Jacobian comes with the trial: an accepted step (the rule) needs no second FK pass.
                r_new, A_new = residual(q + dq)
                new_cost = float(r_new @ r_new)
                if new_cost <= cost or lam > 1e6:
                    break
                lam *= 10.0
            if new_cost > cost:
                break
            q = q + dq
            lam = max(lam / 10.0, 1e-8)
            converged = cost - new_cost < tolerance * max(cost, 1.0) or np.max(np.abs(dq)) < step_tolerance
            cost, r, A = new_cost, r_new, A_new
            if converged:
                break
        return q

    def node_values(self, k: int, q: np.ndarray, v: np.ndarray) -> gtsam.Values:
        """Initial values of node k's variables (q, q̇, unit NavStates) from (q, q̇)."""
        values = gtsam.Values()
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        values.insert(keys.Q(k), q)
        values.insert(keys.V(k), v)
        mdl, data = self.model.model, self.model.data
        pin.forwardKinematics(mdl, data, self.model.to_pin(q), self.model.to_pin(v))
        pin.updateFramePlacements(mdl, data)
        for u in self.units:
            fid = self.model.frame_id(f"{u}_imu")
            oMf = data.oMf[fid]
            values.insert(keys.X(u, k), gtsam.Pose3(gtsam.Rot3(oMf.rotation), oMf.translation))
            values.insert(keys.W(u, k), oMf.rotation @ pin.getFrameVelocity(mdl, data, fid, _LOCAL).linear)
        return values

    def _unit_of_key(self, key: int) -> str:
        return UNIT_NAMES[gtsam.Symbol(key).index() // keys.UNIT_STRIDE]

    def _imu_consistent_velocities(self, values: gtsam.Values, k0: int, k1: int, pims: dict) -> None:
        """Initial unit velocities that agree with both the kinematics and the IMU.

        The velocities of FK(q̂, q̂̇) from the smoothed inverse geometry miss the
        swing's peaks by tenths of a m/s, while preintegration pins velocity
        increments to mm/s: at the initial guess the IMU factors held over 99 % of
        the cost, and Levenberg–Marquardt spent its first iterations reconciling them.
        So per unit and axis the velocities ``W_k`` solve the linear least-squares
        problem ``Σ |W_k − W_k^FK|²/σ_link² + Σ |W_k+1 − W_k − (R_k Δv_k + g Δt_k)|²/σ_Δv,k²``
        (the velocity rows of the IMU factor at zero bias, rotations from FK), a
        tridiagonal system.
        """
        from scipy.linalg import solveh_banded

        n = k1 - k0
        gravity = np.asarray(GRAVITY, dtype=float)
        for u in self.imu_units:
            W_fk = np.stack([values.atVector(keys.W(u, k)) for k in range(k0, k1)])
            d = np.zeros((n - 1, 3))
            weight = np.zeros(n - 1)
            for i in range(n - 1):
                pim = pims.get((u, k0 + i))
                if pim is None:
                    continue
                R = values.atPose3(keys.X(u, k0 + i)).rotation().matrix()
                d[i] = R @ pim.deltaVij() + gravity * pim.deltaTij()
                weight[i] = 3.0 / max(float(np.trace(pim.preintMeasCov()[6:9, 6:9])), 1e-12)
            w_link = 1.0 / self.link_sigmas.velocity**2
            # Banded (upper form) normal matrix of the chain: diagonal and super-diagonal.
            diag = np.full(n, w_link)
            diag[:-1] += weight
            diag[1:] += weight
            banded = np.zeros((2, n))
            banded[0, 1:] = -weight
            banded[1] = diag
            rhs = w_link * W_fk
            rhs[:-1] -= weight[:, None] * d
            rhs[1:] += weight[:, None] * d
            W = solveh_banded(banded, rhs)
            for i, k in enumerate(range(k0, k1)):
                values.update(keys.W(u, k), W[i])

    def bias_node(self, k: int) -> int:
        """Bias node of camera node k."""
        return k // self.config.bias_interval

    # ------------------------------------------------------------------ factors
    def node_rows(self, k: int) -> np.ndarray:
        """Rows of ``session.markers`` seen at node k on placed units, grouped by unit as
        :meth:`unit_observations` lists them."""
        return np.array([r for rows in self.unit_observations(k).values() for r in rows], dtype=np.int64)

    def resolved_observations(
        self, rows: np.ndarray, predicted_imu: np.ndarray | None = None, *, trusted: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Observation rows with their planar-pose flips resolved: ``(w_T_imu, covariance, flipped)``.

        ``predicted_imu`` (N, 4, 4; NaN rows: no prediction) holds each row's predicted
        ``w_T_imu``.  A ``trusted`` prediction (a smoothed estimate) picks whichever
        solution fits it better; an untrusted one (the initial guess) overrides the
        main solution only when it is implausible and the alternative far better
        (:func:`gaitsam.factors.marker.choose_ippe_solutions`).  The returned pose is
        the IMU pose the chosen solution implies, its covariance moved onto the IMU
        frame (``Ad(imu_T_m) Σ Ad(imu_T_m)ᵀ``, the form of ``marker_prior_factor``).
        """
        rows = np.asarray(rows, dtype=np.int64)
        flipped = np.zeros(rows.size, dtype=bool)
        if self.config.resolve_flips and predicted_imu is not None and rows.size:
            predicted_marker = predicted_imu @ self._obs_imu_T_m[rows]
            options = dict(gate=0.0, margin=1.0) if trusted else {}
            _, flipped = marker.choose_ippe_solutions(
                self._obs_pose[rows], self._obs_alt[rows], predicted_marker, self._obs_info[rows], **options
            )
        pose = np.where(flipped[:, None, None], self._obs_imu_alt[rows], self._obs_imu[rows])
        cov = np.where(flipped[:, None, None], self._obs_cov_imu_alt[rows], self._obs_cov_imu[rows])
        return pose, cov, flipped

    def at_node_time(
        self, rows: np.ndarray, node_of_row: np.ndarray, imu_pose: np.ndarray, values: gtsam.Values
    ) -> np.ndarray:
        """Observed ``w_T_imu`` (N, 4, 4) moved from each observation's time to its node's.

        Frames of different cameras that share a node (``node_merge_tolerance_s``) are
        up to a few ms from the node's time; at heel-swing rates that is a degree.
        Over Δ = t_node − t_obs the unit moves by its body twist,
        ``T(t_obs + Δ) ≈ T(t_obs) · Exp(Δ [ω; Rᵀ v])``: ω is the gyroscope at the
        observation (IMU frame), v the unit's world velocity at the node in ``values``
        (the initial guess or a previous solution).  To first order in Δ, which at
        Δ ≤ 4 ms leaves under 0.1 mm and 0.01° for gait's accelerations.
        """
        dt = self._obs_node_dt[rows]
        moving = np.abs(dt) > 1e-6
        if not np.any(moving):
            return imu_pose
        out = imu_pose.copy()
        idx = np.flatnonzero(moving)
        velocity = np.array(
            [values.atVector(keys.W(self.units[self._obs_unit_index[rows[i]]], int(node_of_row[i]))) for i in idx]
        )
        omega = self._obs_gyro[rows[idx]]
        missing = ~np.all(np.isfinite(omega), axis=1)
        if np.any(missing):
            # No IMU sample for this unit: the angular velocity of the kinematics instead.
            omega[missing] = [self._unit_angular_velocity(values, rows[i], int(node_of_row[i])) for i in idx[missing]]
        R = out[idx, :3, :3]
        out[idx, :3, :3] = R @ Rotation.from_rotvec(omega * dt[idx, None]).as_matrix()
        out[idx, :3, 3] += velocity * dt[idx, None]
        return out

    def _unit_angular_velocity(self, values: gtsam.Values, r: int, k: int) -> np.ndarray:
        """Body angular velocity of observation r's unit at node k from (q, q̇) in ``values``."""
        unit = self.units[self._obs_unit_index[r]]
        mdl, data = self.model.model, self.model.data
        q, v = values.atVector(keys.Q(k)), values.atVector(keys.V(k))
        pin.forwardKinematics(mdl, data, self.model.to_pin(q), self.model.to_pin(v))
        return pin.getFrameVelocity(mdl, data, self.model.frame_id(f"{unit}_imu"), _LOCAL).angular.copy()

    def marker_factors(
        self,
        k: int,
        predicted_imu_poses: dict[str, np.ndarray] | None = None,
        *,
        trusted: bool = False,
        resolved: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> list:
        """One robust marker-pose factor per observation at node k.

        ``predicted_imu_poses`` (``unit -> w_T_imu``) drives the choice between the
        main and the alternative IPPE solution when ``resolve_flips`` is on
        (:meth:`resolved_observations`, which also says what ``trusted`` does).
        ``resolved`` is that method's answer for :meth:`node_rows` of k, when the
        caller has it for a whole window.
        """
        cfg = self.config
        rows = self.node_rows(k)
        if resolved is None:
            predicted = None
            if predicted_imu_poses is not None:
                predicted = np.full((rows.size, 4, 4), np.nan)
                for i, r in enumerate(rows):
                    u = self.units[self._obs_unit_index[r]]
                    if u in predicted_imu_poses:
                        predicted[i] = predicted_imu_poses[u]
            resolved = self.resolved_observations(rows, predicted, trusted=trusted)
        imu_pose, imu_cov, flipped = resolved
        self.flips_resolved_ += int(np.count_nonzero(flipped))
        out = []
        for i, r in enumerate(rows):
            u = self.units[self._obs_unit_index[r]]
            role = str(self._obs_role[r])
            if cfg.bracelet_variables and role != "central":
                z = self._obs_alt[r] if flipped[i] else self._obs_pose[r]
                cov = self._obs_cov_alt[r] if flipped[i] else self._obs_cov[r]
                out.append(
                    marker.bracelet_marker_factor(
                        u,
                        role,
                        k,
                        _pose3(z),
                        _pose3(self._v_T_imu[u]),
                        cov,
                        cfg.marker_kernel,
                        cfg.marker_kernel_threshold,
                    )
                )
            else:
                out.append(
                    marker.imu_pose_prior_factor(
                        u, k, imu_pose[i], imu_cov[i], cfg.marker_kernel, cfg.marker_kernel_threshold
                    )
                )
        return out

    def node_factors(
        self,
        k: int,
        predicted_imu_poses: dict[str, np.ndarray] | None = None,
        *,
        trusted: bool = False,
        q_guess: np.ndarray | None = None,
        include_link: bool = True,
        resolved: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> list:
        """Factors on node k alone: markers, kinematic link, c1 and the knee limit.

        With ``q_guess``, the knee limit is added only where a knee is within 25° of it.
        ``include_link=False`` leaves the kinematic link out (the batch smoother
        linearises it itself, :class:`gaitsam.factors.kinematic.KinematicLinkBatch`).
        ``resolved`` as in :meth:`marker_factors`.
        """
        cfg = self.config
        out = self.marker_factors(k, predicted_imu_poses, trusted=trusted, resolved=resolved)
        if include_link:
            out.extend(kinematic.kinematic_link_factors(self.model, self.units, k, self.link_sigmas))
        if cfg.use_mean_angle_prior:
            out.append(priors.mean_angle_prior(k, self.mean_angle_sigmas))
        if cfg.use_knee_limit and (q_guess is None or np.max(q_guess[_KNEES]) > np.deg2rad(cfg.knee_limit_deg - 25.0)):
            # The hinge is inactive (and costs a Python call for nothing) far inside the limit.
            out.append(
                priors.knee_limit_factor(k, np.deg2rad(cfg.knee_limit_deg), np.deg2rad(cfg.knee_limit_sigma_deg))
            )
        return out

    def transition_factors(self, k: int) -> list:
        """Factors between nodes k and k+1: motion prior, IMU preintegration, bias walk."""
        cfg = self.config
        t0, t1 = float(self.nodes.t[k]), float(self.nodes.t[k + 1])
        out = []
        if cfg.use_motion_prior:
            out.append(priors.motion_prior(k, t1 - t0, self.motion_density))
        if cfg.use_imu:
            j0, j1 = self.bias_node(k), self.bias_node(k + 1)
            for u in self.imu_units:
                pim = self._imu[u].preintegrate(self.imu_params, gtsam.imuBias.ConstantBias(), t0, t1)
                if pim is not None:
                    out.append(imu.imu_factor(u, k, j0, pim))
                if j1 != j0:
                    dt = cfg.bias_interval * float(np.median(np.diff(self.nodes.t))) if len(self.nodes) > 1 else t1 - t0
                    out.append(imu.bias_random_walk_factor(u, j0, dt, self.imu_noise))
        return out

    def anchor_factors(self, k0: int, q0: np.ndarray | None = None, v0: np.ndarray | None = None) -> list:
        """Priors that fix the gauge of a window starting at node k0.

        The first bias node of each unit gets the calibration prior; q̇ and the unit
        velocities a weak prior (the first update is otherwise indeterminate).
        """
        cfg = self.config
        out = []
        if cfg.use_imu:
            for u in self.imu_units:
                out.append(
                    imu.bias_prior_factor(u, self.bias_node(k0), cfg.acc_bias_prior_sigma, cfg.gyro_bias_prior_sigma)
                )
        if v0 is not None:
            out.append(priors.vector_prior(keys.V(k0), v0, 10.0))
        return out

    # ------------------------------------------------------------------ Fourier
    def fourier_layout(self, k0: int, k1: int) -> np.ndarray:
        """Coefficient node times spanning nodes ``[k0, k1)``."""
        t0, t1 = float(self.nodes.t[k0]), float(self.nodes.t[k1 - 1])
        spacing = self.config.fourier_node_spacing_s
        count = max(1, int(np.ceil((t1 - t0) / spacing)))
        return t0 + spacing * np.arange(count + 1)

    def fourier_sigmas(self) -> tuple[np.ndarray, np.ndarray]:
        """Standard deviations of q and q̇ about the Fourier series (18 each, SI)."""
        cfg = self.config
        q_sig = np.full(N_DOF, np.deg2rad(cfg.fourier_angle_sigma_deg))
        q_sig[TRANSLATION_INDICES] = cfg.fourier_translation_sigma_m
        return q_sig, cfg.fourier_velocity_factor * q_sig

    def fourier_factors(self, k0: int, k1: int, tau: np.ndarray, frequency: float) -> list:
        """Fourier, phase and coefficient-walk factors for nodes ``[k0, k1)``."""
        cfg = self.config
        H = cfg.fourier_harmonics
        q_sig, v_sig = self.fourier_sigmas()
        out = []
        for k in range(k0, k1):
            j, w = self.fourier_slot(float(self.nodes.t[k]), tau)
            out.append(fourier.fourier_factor(k, j, w, H, q_sig, v_sig))
            if k + 1 < k1:
                dt = float(self.nodes.t[k + 1] - self.nodes.t[k])
                out.append(fourier.phase_factor(k, dt, cfg.phase_sigma, cfg.frequency_walk_sigma))
        for j in range(tau.size - 1):
            out.append(
                fourier.coefficient_random_walk(j, float(tau[j + 1] - tau[j]), H, cfg.fourier_coefficient_walk_sigma)
            )
        # Gauge: the phase origin is arbitrary (the coefficients absorb a shift); the
        # frequency gets a weak pull to the initial estimate.
        out.append(priors.vector_prior(keys.P(k0), np.array([0.0, frequency]), np.array([1e-3, 2.0])))
        return out

    @staticmethod
    def fourier_slot(t: float, tau: np.ndarray) -> tuple[int, float]:
        """Coefficient interval ``j`` and interpolation weight of ``C(j+1)`` at time t."""
        j = int(np.clip(np.searchsorted(tau, t, side="right") - 1, 0, tau.size - 2))
        w = float(np.clip((t - tau[j]) / (tau[j + 1] - tau[j]), 0.0, 1.0))
        return j, w

    # ------------------------------------------------------------------ windows
    def build(
        self,
        k0: int,
        k1: int,
        q_init: np.ndarray | None = None,
        v_init: np.ndarray | None = None,
        estimate: gtsam.Values | None = None,
        series: tuple[np.ndarray, np.ndarray] | None = None,
        batched_links: bool = False,
    ) -> Window:
        """The whole graph and initial values for nodes ``[k0, k1)``.

        With ``batched_links`` the kinematic links are not ``CustomFactor``s in the
        graph but one :class:`gaitsam.factors.kinematic.KinematicLinkBatch` in
        ``Window.links``, which the caller must add to every error and linearisation
        (:func:`gaitsam.estimators.smoother.levenberg_marquardt` does).

        With ``estimate`` (a previous solution of the same window), marker flips are
        resolved against it and it becomes the initial values.  With ``series``
        (q and q̇ of a fitted Fourier series at the window's nodes, each (n, 18)) the
        Fourier family enters as fixed-series priors (block-coordinate smoothing,
        :class:`gaitsam.estimators.smoother.SeriesFit`); without it, as the joint
        factors over coefficient and phase variables.
        """
        cfg = self.config
        if k1 - k0 < 2:
            raise ValueError(f"a window needs at least 2 nodes, got [{k0}, {k1})")
        if q_init is None or v_init is None:
            q_init, v_init = self.initial_trajectory(k0, k1)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        pims: dict[tuple[str, int], gtsam.PreintegratedImuMeasurements] = {}
        for i, k in enumerate(range(k0, k1)):
            values.insert(self.node_values(k, q_init[i], v_init[i]))
        # Flips of the whole window at once, against the initial guess or the estimate.
        source = values if estimate is None else estimate
        node_rows = [self.node_rows(k) for k in range(k0, k1)]
        rows = np.concatenate(node_rows) if node_rows else np.zeros(0, dtype=np.int64)
        node_of_row = np.repeat(np.arange(k0, k1), [r.size for r in node_rows])
        predicted = None
        if cfg.resolve_flips:
            predicted = np.empty((rows.size, 4, 4))
            for i, (k, r) in enumerate(zip(node_of_row, rows)):
                predicted[i] = source.atPose3(keys.X(self.units[self._obs_unit_index[r]], int(k))).matrix()
        imu_pose, imu_cov, flipped = self.resolved_observations(rows, predicted, trusted=estimate is not None)
        if cfg.shift_observations_to_nodes:
            imu_pose = self.at_node_time(rows, node_of_row, imu_pose, source)
        splits = np.cumsum([r.size for r in node_rows])[:-1]
        resolved = zip(np.split(imu_pose, splits), np.split(imu_cov, splits), np.split(flipped, splits))
        for k, node_resolved in zip(range(k0, k1), resolved):
            q_guess = source.atVector(keys.Q(k))
            node = self.node_factors(
                k,
                trusted=estimate is not None,
                q_guess=q_guess,
                include_link=not batched_links,
                resolved=node_resolved,
            )
            for f in node:
                graph.add(f)
            if k + 1 < k1:
                for f in self.transition_factors(k):
                    graph.add(f)
                    if isinstance(f, gtsam.ImuFactor):
                        pims[(self._unit_of_key(f.keys()[0]), k)] = f.preintegratedMeasurements()
        if cfg.use_imu and estimate is None:
            self._imu_consistent_velocities(values, k0, k1, pims)
        if cfg.use_imu:
            for j in range(self.bias_node(k0), self.bias_node(k1 - 1) + 1):
                for u in self.imu_units:
                    values.insert(keys.B(u, j), gtsam.imuBias.ConstantBias())
        for f in self.anchor_factors(k0, q_init[0], v_init[0]):
            graph.add(f)
        if cfg.bracelet_variables:
            for u in self.units:
                for role in ("left", "right"):
                    values.insert(keys.M(u, role), _pose3(self._v_T_m[(u, role)]))
                    graph.add(
                        marker.bracelet_prior_factor(
                            u,
                            role,
                            _pose3(self._v_T_m[(u, role)]),
                            np.deg2rad(cfg.bracelet_rotation_sigma_deg),
                            cfg.bracelet_position_sigma_m,
                        )
                    )
        tau = None
        if cfg.use_fourier and series is not None:
            q_sig, v_sig = self.fourier_sigmas()
            for i, k in enumerate(range(k0, k1)):
                graph.add(fourier.series_prior_factor(k, series[0][i], series[1][i], q_sig, v_sig))
        elif cfg.use_fourier:
            t = self.nodes.t[k0:k1]
            frequency = gait_frequency(t, q_init)
            tau = self.fourier_layout(k0, k1)
            phase = frequency * (t - t[0])
            for i, k in enumerate(range(k0, k1)):
                values.insert(keys.P(k), np.array([phase[i], frequency]))
            H = cfg.fourier_harmonics
            spacing = cfg.fourier_node_spacing_s
            for j, tj in enumerate(tau):
                near = np.abs(t - tj) <= max(spacing, np.pi * 2 / frequency)
                values.insert(keys.C(j), fourier.fit_coefficients(q_init[near], phase[near], H, ridge=1e-3))
            for f in self.fourier_factors(k0, k1, tau, frequency):
                graph.add(f)
        if estimate is not None:
            values = gtsam.Values(estimate)
        links = None
        if batched_links:
            links = kinematic.KinematicLinkBatch(self.model, self.units, range(k0, k1), self.link_sigmas)
        return Window(k0=k0, k1=k1, graph=graph, values=values, fourier_nodes=tau, links=links)


def smooth_trajectory(t: np.ndarray, Q: np.ndarray, window_s: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Savitzky–Golay smoothing (cubic, ~0.15 s) of a frame-wise trajectory, and its derivative.

    Frame-wise inverse geometry jitters by degrees from frame to frame; finite
    differences of it would give velocities of hundreds of degrees per second and
    an initial motion-prior error that costs the optimiser many iterations.
    """
    from scipy.signal import savgol_filter

    n = t.size
    if n < 5:
        V = np.gradient(Q, t, axis=0) if n > 1 else np.zeros_like(Q)
        return Q, V
    dt = float(np.median(np.diff(t)))
    window = min(n - (1 - n % 2), max(5, round(window_s / dt) | 1))
    Qs = savgol_filter(Q, window, 3, axis=0, mode="interp")
    Vs = savgol_filter(Q, window, 3, deriv=1, delta=dt, axis=0, mode="interp")
    return Qs, Vs


def gait_frequency(t: np.ndarray, q: np.ndarray, band_hz: tuple[float, float] = (0.4, 1.6)) -> float:
    """Stride frequency (rad/s) from the spectral peak of the hip flexion angles.

    Both hips oscillate once per stride; their summed power spectrum peaks at the
    stride frequency inside ``band_hz`` (slow walking to running strides).
    """
    t = np.asarray(t, dtype=float)
    if t.size < 16 or t[-1] - t[0] < 2.0 / band_hz[0]:
        return 2 * np.pi * 0.9
    grid = np.linspace(t[0], t[-1], t.size)
    dt = grid[1] - grid[0]
    power = np.zeros(t.size // 2 + 1)
    for name in ("hip_flexion_r", "hip_flexion_l"):
        x = np.interp(grid, t, q[:, COORDINATE_INDEX[name]])
        x = (x - x.mean()) * np.hanning(x.size)
        power += np.abs(np.fft.rfft(x, n=t.size)) ** 2
    freqs = np.fft.rfftfreq(t.size, dt)
    band = (freqs >= band_hz[0]) & (freqs <= band_hz[1])
    i = np.flatnonzero(band)[int(np.argmax(power[band]))]
    # Parabolic interpolation of the peak for sub-bin resolution.
    if 0 < i < power.size - 1:
        a, b, c = np.log(power[i - 1] + 1e-30), np.log(power[i] + 1e-30), np.log(power[i + 1] + 1e-30)
        shift = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else 0.0
        f = freqs[i] + shift * (freqs[1] - freqs[0])
    else:
        f = freqs[i]
    return float(2 * np.pi * f)
