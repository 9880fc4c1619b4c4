"""Online factor-graph smoothing: iSAM2 and a fixed-lag smoother over a live stream.

The graph is the batch smoother's (:mod:`gaitsam.factors`, DESIGN.md "The factor
graph"), grown one camera node at a time:

- per node k: joint coordinates ``Q(k)`` and velocities ``V(k)``, and per unit the
  IMU-frame pose ``X(u, k)``, its world velocity ``W(u, k)`` and a bias ``B(u, k)``
  (one bias per node with a random walk: a bias shared by many nodes sits in every
  clique and makes reading an estimate cost time in proportion to the history,
  ENGINEERING-NOTES; ``SmootherConfig.bias_interval`` is the batch smoother's);
- marker observations as GTSAM's built-in robust ``PriorFactorPose3`` on ``X``;
- IMU preintegration as the built-in ``ImuFactor`` plus a bias random walk;
- the kinematic link, the mean-angle prior (paper c1), the knee-extension limit and
  the white-noise-on-acceleration motion prior (the smoother's form of EKF-CA).
  Fourier periodicity and bracelet transforms as variables are batch-only.

Times are on the camera clock: IMU samples are shifted by the session's
``imu_to_camera_offset``, as the batch smoother does, and buffered until the camera
frame that closes their interval arrives (:class:`StreamingPreintegrator`).

Two traps of GTSAM's Python wrapper shape this module (ENGINEERING-NOTES):

- A ``CustomFactor`` called from inside iSAM2 receives a copy of the whole
  ``Values``, so its cost grows with the trial.  The Python factors (kinematic link,
  knee limit) are therefore linearised *here*, once, at the predicted state of the
  new node, and handed to iSAM2 as ``LinearContainerFactor``s of pre-whitened
  ``JacobianFactor``s.  The prediction propagates the last (q, q̇) with the motion
  model and each unit's NavState with its IMU preintegration, so the linearisation
  point is within one frame of motion of the answer.  Near full knee extension that
  single linearisation can cross onto the hyperextended mirror branch of the leg, so
  the predicted knee is kept flexed (``OnlineSettings.knee_branch_margin_deg``).
- ``IncrementalFixedLagSmoother`` marginalises every variable whose timestamp left
  the window at *each* update, and each marginalisation re-eliminates the whole
  window (11 ms per frame with a 1 s lag here).  Variables are therefore stamped in
  blocks (``OnlineSettings.marginalize_every_s``): a block leaves the window at once,
  and the other updates cost what a plain iSAM2 update costs (about 1 ms).

Estimates
---------
Each camera frame yields a *filtered* estimate at once: the newest node's (q, q̇)
after the update (``Estimate.smoothed = False``).  Once a node is
``OnlineSettings.smoothed_lag_s`` old, its *smoothed* estimate (with the information
of the frames that followed it) is released (``smoothed = True``): see
:meth:`OnlineSmootherStream.pop_smoothed`.  :meth:`OnlineSmootherStream.finish`
returns the trajectory: for iSAM2 the full-history smoothed solution, for the
fixed-lag smoother each node's estimate when it left the window.

References
----------
Kaess et al., "iSAM2: Incremental smoothing and mapping using the Bayes tree",
IJRR 31(2):216–235, 2012.
Forster et al., "On-Manifold Preintegration for Real-Time Visual-Inertial
Odometry", IEEE T-RO 33(1):1–21, 2017.
Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, fields

import gtsam
import numpy as np

from gaitsam.conventions import N_DOF, TRANSLATION_INDICES, pose_from_position_quat
from gaitsam.estimators.base import ConfigError, Estimate, Estimator, OnlineEstimator, check_positive
from gaitsam.estimators.smoother import SmootherConfig
from gaitsam.factors import imu as imu_factors
from gaitsam.factors import keys, kinematic, marker, priors
from gaitsam.model import LowerLimbModel
from gaitsam.trajectory import Trajectory


# ============================================================================ settings
@dataclass
class OnlineSettings:
    """Settings of the online estimators that :class:`SmootherConfig` does not hold.

    ``SmootherConfig`` already has ``lag_s`` (the fixed-lag window),
    ``relinearize_threshold`` and ``relinearize_skip``; these are the rest.  They are
    read from a mapping ``config.online`` when the config has one (the ``[online]``
    table of a TOML file), or passed to the estimator directly.

    Attributes
    ----------
    smoothed_lag_s : float
        Age of a node (s) at which its smoothed estimate is released.  For the
        fixed-lag smoother it must not exceed ``SmootherConfig.lag_s``.
    marginalize_every_s : float
        Fixed-lag smoother only: variables are time-stamped in blocks of this length,
        so that a whole block is marginalised at once (the window then holds between
        ``lag_s`` and ``lag_s + marginalize_every_s`` of history).
    relinearize : bool
        Let iSAM2 relinearise the nonlinear C++ factors (IMU, marker priors) when a
        variable's change exceeds ``relinearize_threshold``.  q and q̇ are never
        relinearised: every factor on them is linear or linearised here.
    wildfire_threshold : float
        iSAM2's back-substitution stops where the update falls below this.
    node_merge_tolerance_s : float
        Camera frames closer in time than this share one node, at the first frame's
        time (synchronised cameras).  Free-running cameras give every frame its own
        node: merging the paper's two cameras, 4 ms apart, into one node halved the
        cost but cost 0.2° of accuracy on paper2021.  At least 1 ms: nodes closer than
        that make the IMU and motion-prior factors numerically indeterminate.
    filtered_std : bool
        Compute the marginal standard deviation of the filtered q (one marginal
        covariance query per frame, on top of the update).
    knee_branch_margin_deg : float or None
        The predicted knee is kept flexed by at least this much (OpenSim knee_angle ≤
        −margin) before the Python factors are linearised at it, so that the estimate
        cannot cross the straight leg onto the hyperextended mirror branch; None turns
        the guard off.
    """

    smoothed_lag_s: float = 0.5
    marginalize_every_s: float = 1.0
    relinearize: bool = False
    wildfire_threshold: float = 0.01
    node_merge_tolerance_s: float = 0.002
    filtered_std: bool = False
    knee_branch_margin_deg: float | None = 2.0

    def __post_init__(self) -> None:
        check_positive("online.smoothed_lag_s", self.smoothed_lag_s, allow_zero=True)
        check_positive("online.marginalize_every_s", self.marginalize_every_s, allow_zero=True)
        check_positive("online.wildfire_threshold", self.wildfire_threshold, allow_zero=True)
        if not self.node_merge_tolerance_s >= 0.001:
            raise ConfigError(
                f"online.node_merge_tolerance_s must be at least 0.001 s, got {self.node_merge_tolerance_s!r}"
            )
        if self.knee_branch_margin_deg is not None:
            check_positive("online.knee_branch_margin_deg", self.knee_branch_margin_deg, allow_zero=True)
        for name in ("relinearize", "filtered_std"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"online.{name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_mapping(cls, values: dict | None) -> OnlineSettings:
        """Build from the ``[online]`` table; unknown keys are refused (a typo must not pass)."""
        values = dict(values or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"[online]: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**values)


# ============================================================================ linearisation
def linearized_factor(
    terms: Sequence[tuple[int, object, np.ndarray]], error: np.ndarray, sigmas: np.ndarray
) -> gtsam.LinearContainerFactor:
    """A nonlinear residual, linearised once, as a factor iSAM2 runs without Python.

    Parameters
    ----------
    terms : sequence of (key, value, H)
        Each variable's key, its linearisation point (a GTSAM value or vector) and
        the Jacobian of ``error`` with respect to it (right perturbations, the
        variable's GTSAM tangent space).
    error : (m,) array
        The residual at the linearisation point.
    sigmas : (m,) array
        Its standard deviations.

    Notes
    -----
    The factor's error at x is ``½‖Σ Hᵢ·Local(x̄ᵢ, xᵢ)/σ + e/σ‖²``: GTSAM's
    ``LinearContainerFactor`` shifts the right-hand side itself when iSAM2 moves the
    linearisation point.  The Python ``JacobianFactor`` constructor takes at most
    three keys, so the whitened blocks go through ``GaussianConditional``
    (ENGINEERING-NOTES).
    """
    inv_sigma = 1.0 / np.asarray(sigmas, dtype=float)
    blocks = [(key, inv_sigma[:, None] * np.asarray(H, dtype=float)) for key, _, H in terms]
    rhs = -inv_sigma * np.asarray(error, dtype=float)
    conditional = gtsam.GaussianConditional(blocks, 1, rhs, gtsam.noiseModel.Unit.Create(rhs.size))
    point = gtsam.Values()
    for key, value, _ in terms:
        point.insert(key, value)
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(conditional), point)


# ============================================================================ IMU stream
class StreamingPreintegrator:
    """One unit's IMU preintegration between consecutive nodes, fed sample by sample.

    The same centred zero-order hold as :class:`gaitsam.factors.imu.ImuSegments`: each
    sample holds from the mid-point to its predecessor to the mid-point to its
    successor, and the sample straddling a node time is cut there.  Samples are
    buffered until a node closes the interval, because on the camera clock an IMU
    sample can arrive before the camera frame it precedes is due (a positive
    ``imu_to_camera_offset``).  When the newest sample is older than the node, it
    holds up to the node time.  A gap longer than ``max_gap`` between samples, or
    since the last sample at a node, breaks the interval: that interval yields no IMU
    factor (the kinematic link still ties the nodes).

    Parameters
    ----------
    params : gtsam.PreintegrationParams
    max_gap : float
        Longest tolerated gap between samples (s).
    """

    def __init__(self, params: gtsam.PreintegrationParams, max_gap: float) -> None:
        self.params = params
        self.max_gap = float(max_gap)
        self.pim = gtsam.PreintegratedImuMeasurements(params)
        self._samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._integrated_to: float | None = None  # None: before the first node
        self._period = 0.01

    def add_sample(self, t: float, acc: np.ndarray, gyro: np.ndarray) -> None:
        """Take one sample (t on the camera clock, after the previous sample)."""
        t = float(t)
        if self._samples:
            dt = t - self._samples[-1][0]
            if dt <= 0.0:
                return  # a repeated or out-of-order timestamp carries no interval
            if dt <= self.max_gap:
                self._period = 0.9 * self._period + 0.1 * dt
        self._samples.append((t, np.asarray(acc, dtype=float), np.asarray(gyro, dtype=float)))

    def _hold(self, i: int) -> tuple[float, float]:
        """The interval sample i holds over (end +inf for the newest sample)."""
        t_i = self._samples[i][0]
        half = 0.5 * self._period
        if i == 0:
            start = -np.inf
        else:
            t_prev = self._samples[i - 1][0]
            start = t_i - half if t_i - t_prev > self.max_gap else 0.5 * (t_prev + t_i)
        if i == len(self._samples) - 1:
            end = np.inf
        else:
            t_next = self._samples[i + 1][0]
            end = t_i + half if t_next - t_i > self.max_gap else 0.5 * (t_i + t_next)
        return start, end

    def close_interval(self, t_node: float) -> gtsam.PreintegratedImuMeasurements | None:
        """Integrate up to the node time; the interval's measurements, or None when not covered."""
        if self._integrated_to is None or not self._samples:
            return None
        t0 = self._integrated_to
        covered_to = t0
        broken = False
        used = 0
        for i in range(len(self._samples)):
            start, end = self._hold(i)
            if start >= t_node:
                break
            a, b = max(start, t0), min(end, t_node)
            if a > covered_to + 1e-9:
                broken = True  # a gap inside the interval
            if b > a:
                _, acc, gyro = self._samples[i]
                self.pim.integrateMeasurement(acc, gyro, b - a)
                covered_to = max(covered_to, b)
            if end <= t_node:
                used = i  # fully used: older samples can go
        if t_node - self._samples[-1][0] > self.max_gap:
            broken = True  # the newest sample is too old to hold up to the node
        # Keep the last fully used sample: it bounds the hold of its successor.
        for _ in range(used):
            self._samples.popleft()
        self._integrated_to = float(t_node)
        if broken or self.pim.deltaTij() <= 0.0:
            return None
        return self.pim

    def reset(self, t_node: float, bias: gtsam.imuBias.ConstantBias) -> None:
        """Start the next interval at ``t_node``, integrating with ``bias``."""
        self.pim = gtsam.PreintegratedImuMeasurements(self.params, bias)
        self._integrated_to = float(t_node)


# ============================================================================ the graph, node by node
@dataclass
class _NodeEstimate:
    """What the stream keeps of one node after an update."""

    t: float
    q: np.ndarray
    v: np.ndarray
    stamp: float
    poses: dict[str, gtsam.Pose3]
    velocities: dict[str, np.ndarray]
    biases: dict[str, gtsam.imuBias.ConstantBias]


class OnlineSmootherStream(OnlineEstimator):
    """The streaming form of :class:`Isam2Smoother` and :class:`FixedLagSmoother`.

    Feed it :class:`~gaitsam.session.ImuSample` and
    :class:`~gaitsam.session.CameraFrame` items in time order
    (``Session.measurement_stream()``).  ``push`` returns the filtered estimate of
    every camera frame, None for an IMU sample (or a frame before the first unit is
    seen); smoothed estimates wait in :meth:`pop_smoothed`.

    Attributes
    ----------
    filtered_ : list of Estimate
        Every filtered estimate so far.
    smoothed_ : list of Estimate
        Every smoothed estimate released so far.
    timings_ : dict of str to list of float
        Per camera frame: ``push`` wall time, and its ``build`` (prediction and
        linearisation), ``update`` (iSAM2) and ``read`` (estimates) parts (s).
    """

    def __init__(
        self,
        config: SmootherConfig,
        settings: OnlineSettings,
        session,
        *,
        fixed_lag: bool,
        method: str,
    ) -> None:
        _check_online_config(config, settings, fixed_lag)
        self.config = config
        self.settings = settings
        self.fixed_lag = fixed_lag
        self.method = method
        self.model = LowerLimbModel(session.subject)
        self.units = [u for u in session.unit_names if u in session.subject.units]
        if not self.units:
            raise ConfigError(
                f"session {session.name!r} has no IMU stream of a unit known to its subject "
                f"({sorted(session.subject.units)}); nothing to estimate"
            )
        self.cameras = dict(session.cameras)
        self.imu_offset = float(session.imu_to_camera_offset or 0.0)
        placements = session.subject.units
        self.imu_T_marker = {
            (u, role): gtsam.Pose3(np.linalg.inv(placements[u].unit_T_imu) @ placements[u].unit_T_marker(role))
            for u in placements
            for role in ("central", "left", "right")
        }
        self.unit_T_marker = {
            (u, role): placements[u].unit_T_marker(role) for u in placements for role in ("central", "left", "right")
        }
        # The node rate scales the per-node c1 prior (priors.mean_angle_sigmas); a
        # replayed session knows it, a live one without markers yet gets 60 Hz per camera.
        if len(session.markers):
            from gaitsam.estimators.graph import node_table

            self.node_rate_hz = node_table(session.markers, settings.node_merge_tolerance_s).rate_hz()
        else:
            self.node_rate_hz = 60.0 * max(1, len(session.cameras))
        self._setup_noise()
        self._backend = self._make_backend()
        self._preintegrators = {u: StreamingPreintegrator(self._imu_params, config.imu_max_gap_s) for u in self.units}
        self._nodes: list[_NodeEstimate] = []
        self._pending_smoothed: deque[int] = deque()  # node indices whose smoothed estimate is due
        self._released = 0  # nodes whose smoothed estimate has been released
        self._ready: list[Estimate] = []
        self._final: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # fixed lag: values when marginalised
        self.filtered_: list[Estimate] = []
        self.smoothed_: list[Estimate] = []
        self.timings_: dict[str, list[float]] = {"push": [], "build": [], "update": [], "read": []}
        self.counts_ = {"marker_factors": 0, "flips_resolved": 0, "imu_factors": 0, "imu_gaps": 0, "frames": 0}

    # ------------------------------------------------------------------ setup
    def _setup_noise(self) -> None:
        c = self.config
        self._marker_rotation_sigma = np.deg2rad(c.marker_rotation_sigma_deg)
        self._link_sigmas = kinematic.LinkSigmas(
            rotation=np.deg2rad(c.link_rotation_sigma_deg),
            position=c.link_position_sigma_m,
            velocity=c.link_velocity_sigma_mps,
        )
        self._imu_noise = imu_factors.ImuNoise(
            acc_noise_density=c.acc_noise_density,
            gyro_noise_density=c.gyro_noise_density,
            acc_bias_random_walk=c.acc_bias_random_walk,
            gyro_bias_random_walk=c.gyro_bias_random_walk,
            integration_sigma=c.integration_sigma,
        )
        self._imu_params = imu_factors.preintegration_params(self._imu_noise)
        self._mean_angle_sigmas = priors.mean_angle_sigmas(
            np.deg2rad(c.mean_angle_sigma_deg), c.mean_angle_relative_variances, self.node_rate_hz, c.mean_angle_rate_hz
        )
        density = np.full(N_DOF, c.motion_angular_density)
        density[TRANSLATION_INDICES] = c.motion_translation_density
        self._motion_density = density

    def _make_backend(self):
        c, s = self.config, self.settings
        params = gtsam.ISAM2Params()  # no keyword arguments (ENGINEERING-NOTES)
        thresholds = gtsam.ISAM2ThresholdMap()
        # q and q̇ enter only linear or pre-linearised factors: never relinearise them.
        thresholds.insert(("q", np.full(N_DOF, 1e12)))
        thresholds.insert(("v", np.full(N_DOF, 1e12)))
        thresholds.insert(("x", np.full(6, c.relinearize_threshold)))
        thresholds.insert(("w", np.full(3, c.relinearize_threshold)))
        thresholds.insert(("b", np.full(6, c.relinearize_threshold)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = c.relinearize_skip
        params.enableRelinearization = s.relinearize
        gauss_newton = gtsam.ISAM2GaussNewtonParams()
        gauss_newton.setWildfireThreshold(s.wildfire_threshold)
        params.setOptimizationParams(gauss_newton)
        if self.fixed_lag:
            return gtsam.IncrementalFixedLagSmoother(c.lag_s, params)
        return gtsam.ISAM2(params)

    # ------------------------------------------------------------------ streaming
    def push(self, measurement) -> Estimate | None:
        """Take one ``ImuSample`` or ``CameraFrame``; return the frame's filtered estimate."""
        if hasattr(measurement, "observations"):
            return self._push_frame(measurement)
        if hasattr(measurement, "acc") and hasattr(measurement, "gyro"):
            integrator = self._preintegrators.get(measurement.unit)
            if integrator is not None and self.config.use_imu:
                integrator.add_sample(float(measurement.t) + self.imu_offset, measurement.acc, measurement.gyro)
            return None
        raise TypeError(
            f"push() takes an ImuSample or a CameraFrame of gaitsam.session, got {type(measurement).__name__}"
        )

    def pop_smoothed(self) -> list[Estimate]:
        """The smoothed estimates released since the last call (oldest first)."""
        out, self._ready = self._ready, []
        return out

    def _push_frame(self, frame) -> Estimate | None:
        start = time.perf_counter()
        t = float(frame.t)
        observations = self._observations(frame)
        merge = bool(self._nodes) and abs(t - self._nodes[-1].t) <= self.settings.node_merge_tolerance_s
        if not self._nodes and not observations:
            return None  # nothing to start from yet
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if not self._nodes:
            k, stamp, predicted = self._first_node(t, observations, graph, values)
        elif merge:
            k, stamp = len(self._nodes) - 1, self._nodes[-1].stamp
            node = self._nodes[-1]
            predicted = node.poses
        else:
            k, stamp, predicted = self._next_node(t, graph, values)
        self._marker_factors(k, observations, predicted, graph)
        built = time.perf_counter()
        self._update(graph, values, stamp, k, new_node=not merge)
        updated = time.perf_counter()
        estimate = self._read(k, self._nodes[k].t, stamp, merged=merge)
        self._release_smoothed(t)
        done = time.perf_counter()
        estimate.latency_s = done - start
        self.filtered_.append(estimate)
        self.counts_["frames"] += 1
        self.timings_["push"].append(done - start)
        self.timings_["build"].append(built - start)
        self.timings_["update"].append(updated - built)
        self.timings_["read"].append(done - updated)
        return estimate

    # ------------------------------------------------------------------ nodes
    def _stamp(self, t: float) -> float:
        block = self.settings.marginalize_every_s
        if block <= 0:
            return t
        return (np.floor(t / block) + 1.0) * block

    def _first_node(self, t, observations, graph, values):
        """Node 0 from inverse geometry of the first frame's unit poses (paper Sec. II.D, x̂_0)."""
        c = self.config
        unit_poses = {}
        for unit, role, z, _alt, _cov in observations:
            if unit not in unit_poses or role == "central":
                unit_poses[unit] = z @ np.linalg.inv(self.unit_T_marker[(unit, role)])
        q = self.model.inverse_geometry(unit_poses)
        v = np.zeros(N_DOF)
        q_sigma = np.full(N_DOF, np.deg2rad(10.0))
        q_sigma[TRANSLATION_INDICES] = 0.05
        v_sigma = np.full(N_DOF, 2.0)
        v_sigma[TRANSLATION_INDICES] = 1.0
        graph.add(priors.vector_prior(keys.Q(0), q, q_sigma))
        # The first node needs a velocity prior, or the first update is indeterminate (ENGINEERING-NOTES).
        graph.add(priors.vector_prior(keys.V(0), v, v_sigma))
        predicted = {}
        velocities = {}
        biases = {}
        for u in self.units:
            predicted[u] = gtsam.Pose3(self.model.frame_pose(q, f"{u}_imu"))
            velocities[u] = np.zeros(3)
            biases[u] = gtsam.imuBias.ConstantBias()
            if c.use_imu:
                graph.add(imu_factors.bias_prior_factor(u, 0, c.acc_bias_prior_sigma, c.gyro_bias_prior_sigma))
        stamp = self._stamp(t)
        self._add_node_variables(0, q, v, predicted, velocities, biases, graph, values)
        self._nodes.append(_NodeEstimate(t, q, v, stamp, predicted, velocities, biases))
        return 0, stamp, predicted

    def _next_node(self, t, graph, values):
        """Predict node k from node k−1 and add its factors (motion prior, IMU, link, priors)."""
        c = self.config
        prev = self._nodes[-1]
        k = len(self._nodes)
        dt = t - prev.t
        # Motion model (white noise on acceleration): constant-velocity prediction.
        q = prev.q + dt * prev.v
        v = prev.v.copy()
        knee_clamped = None
        if self.settings.knee_branch_margin_deg is not None:
            # Pelvis and heel poses admit a hyperextended-knee branch, the mirror image of
            # the flexed one about the straight leg, where the unit poses are blind to the
            # knee at first order (ENGINEERING-NOTES).  The Python factors are linearised
            # once at this prediction, so a prediction that crosses the straight leg drags
            # the estimate onto the mirror branch: keep the predicted knee flexed.
            guard = -np.deg2rad(self.settings.knee_branch_margin_deg)
            knee_clamped = q[priors.KNEE_INDICES] > guard
            q[priors.KNEE_INDICES[knee_clamped]] = guard
            v[priors.KNEE_INDICES[knee_clamped]] = np.minimum(v[priors.KNEE_INDICES[knee_clamped]], 0.0)
        if c.use_motion_prior:
            graph.add(priors.motion_prior(k - 1, dt, self._motion_density))
        poses, velocities, biases = {}, {}, {}
        fk_poses = None
        for u in self.units:
            pim = self._preintegrators[u].close_interval(t) if c.use_imu else None
            if pim is not None:
                state = pim.predict(gtsam.NavState(prev.poses[u], prev.velocities[u]), prev.biases[u])
                poses[u], velocities[u] = state.pose(), state.velocity()
                graph.add(imu_factors.imu_factor(u, k - 1, k - 1, pim))
                self.counts_["imu_factors"] += 1
            else:
                if fk_poses is None:
                    fk_poses = self._fk_prediction(q, v)
                poses[u], velocities[u] = fk_poses[u]
                if c.use_imu:
                    self.counts_["imu_gaps"] += 1
            biases[u] = prev.biases[u]
            if c.use_imu:
                graph.add(imu_factors.bias_random_walk_factor(u, k - 1, dt, self._imu_noise))
        stamp = self._stamp(t)
        self._add_node_variables(k, q, v, poses, velocities, biases, graph, values, knee_clamped)
        self._nodes.append(_NodeEstimate(t, q, v, stamp, poses, velocities, biases))
        return k, stamp, poses

    def _fk_prediction(self, q, v):
        out = {}
        for u in self.units:
            pose = gtsam.Pose3(self.model.frame_pose(q, f"{u}_imu"))
            linear, _ = self.model.frame_velocity(q, v, f"{u}_imu")
            out[u] = (pose, linear)
        return out

    def _add_node_variables(self, k, q, v, poses, velocities, biases, graph, values, knee_clamped=None) -> None:
        c = self.config
        values.insert(keys.Q(k), q)
        values.insert(keys.V(k), v)
        for u in self.units:
            values.insert(keys.X(u, k), poses[u])
            values.insert(keys.W(u, k), np.asarray(velocities[u], dtype=float))
            if c.use_imu:
                values.insert(keys.B(u, k), biases[u])
        # Kinematic link, linearised here at the prediction (Python factor kept out of
        # iSAM2), one factor per unit: the units are joined only through q_k and q̇_k,
        # which keeps the elimination fill-in small.  One Pinocchio pass serves all units.
        error, jac = kinematic.kinematic_link_error(
            self.model, self.units, q, v, [poses[u] for u in self.units], [velocities[u] for u in self.units], True
        )
        sigmas = self._link_sigmas.vector()
        for i, u in enumerate(self.units):
            rows = slice(9 * i, 9 * i + 9)
            terms = [
                (keys.Q(k), q, jac[0][rows]),
                (keys.V(k), v, jac[1][rows]),
                (keys.X(u, k), poses[u], jac[2 + 2 * i][rows]),
                (keys.W(u, k), np.asarray(velocities[u], dtype=float), jac[3 + 2 * i][rows]),
            ]
            graph.add(linearized_factor(terms, error[rows], sigmas))
        if c.use_mean_angle_prior:
            graph.add(priors.mean_angle_prior(k, self._mean_angle_sigmas))
        if c.use_knee_limit:
            # A hinge linearised once is only meaningful where it is active: add it, as a
            # pull towards the limit, for a knee predicted at or beyond the limit.
            limit = np.deg2rad(c.knee_limit_deg)
            e, H = priors.knee_limit_error(q, limit, True)
            H = np.zeros((2, N_DOF))
            H[np.arange(2), priors.KNEE_INDICES] = 1.0  # the hinge's slope where it is active
            active = e > 0
            if np.any(active):
                sig = np.full(int(active.sum()), np.deg2rad(c.knee_limit_sigma_deg))
                graph.add(linearized_factor([(keys.Q(k), q, H[active])], e[active], sig))
        if knee_clamped is not None and np.any(knee_clamped):
            # The guard's soft side: hold a knee predicted past the straight leg at the
            # guard (σ of the knee limit) while the unit poses cannot tell the branches apart.
            H = np.zeros((2, N_DOF))
            H[np.arange(2), priors.KNEE_INDICES] = 1.0
            sig = np.full(int(knee_clamped.sum()), np.deg2rad(c.knee_limit_sigma_deg))
            graph.add(linearized_factor([(keys.Q(k), q, H[knee_clamped])], np.zeros(sig.size), sig))

    # ------------------------------------------------------------------ markers
    def _observations(self, frame):
        """``(unit, role, w_T_marker, alternative or None, covariance)`` per usable row."""
        c = self.config
        obs = frame.observations
        if len(obs) == 0:
            return []
        poses = obs.poses()
        has_alt = np.all(np.isfinite(obs.alt_position), axis=1) & np.all(np.isfinite(obs.alt_quaternion), axis=1)
        alternatives = np.full((len(obs), 4, 4), np.nan)
        if np.any(has_alt):  # one batched conversion per frame (SciPy's per-call cost dominates)
            alternatives[has_alt] = pose_from_position_quat(obs.alt_position[has_alt], obs.alt_quaternion[has_alt])
        w_T_camera = self.cameras.get(frame.camera)
        out = []
        for i in range(len(obs)):
            unit, role = str(obs.unit[i]), str(obs.role[i])
            if unit not in self.units or (unit, role) not in self.imu_T_marker:
                continue
            z = poses[i]
            alt = alternatives[i] if has_alt[i] else None
            cov = marker.marker_sigmas(
                self._marker_rotation_sigma,
                c.marker_position_sigma_m,
                reproj_error=float(obs.reproj_error[i]),
                reference_reproj_error=c.marker_reference_reproj_px,
                w_T_camera=w_T_camera,
                w_T_marker=z,
                depth_factor=c.marker_depth_factor,
            )
            out.append((unit, role, z, alt, cov))
        return out

    def _marker_factors(self, k, observations, predicted, graph) -> None:
        """Marker priors on node k (robust built-in ``PriorFactorPose3`` on the unit's IMU pose)."""
        c = self.config
        for unit, role, z, alt, cov in observations:
            imu_T_m = self.imu_T_marker[(unit, role)]
            if c.resolve_flips and alt is not None:
                # Resolve the planar-pose (IPPE) ambiguity against the IMU prediction.
                predicted_marker = predicted[unit].compose(imu_T_m).matrix()
                z, flipped = marker.choose_ippe_solution(z, alt, predicted_marker, cov)
                self.counts_["flips_resolved"] += int(flipped)
            graph.add(
                marker.marker_prior_factor(
                    unit, k, gtsam.Pose3(z), imu_T_m, cov, c.marker_kernel, c.marker_kernel_threshold
                )
            )
            self.counts_["marker_factors"] += 1

    # ------------------------------------------------------------------ iSAM2
    def _node_keys(self, k: int) -> list[int]:
        out = [keys.Q(k), keys.V(k)]
        for u in self.units:
            out += [keys.X(u, k), keys.W(u, k)]
            if self.config.use_imu:
                out.append(keys.B(u, k))
        return out

    def _update(self, graph, values, stamp: float, k: int, *, new_node: bool) -> None:
        if not self.fixed_lag:
            self._backend.update(graph, values)
            return
        stamps = {key: stamp for key in self._node_keys(k)} if new_node else {}
        # Nodes whose block leaves the window in this update: keep their last estimate.
        cutoff = stamp - self._smoother_lag()
        for j in range(len(self._final), len(self._nodes)):
            if self._nodes[j].stamp >= cutoff or j == k:
                break
            self._final[j] = self._read_qv(j)
            if j >= self._released:
                self._release(j, *self._final[j])
        self._backend.update(graph, values, stamps)

    def _smoother_lag(self) -> float:
        """The lag handed to GTSAM: ``lag_s`` rounded up to whole stamp blocks, so that the
        window always holds at least ``lag_s`` of history."""
        block = self.settings.marginalize_every_s
        if block <= 0:
            return self.config.lag_s
        return float(np.ceil(self.config.lag_s / block - 1e-9) * block)

    def _read_qv(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.asarray(self._backend.calculateEstimateVector(keys.Q(j))),
            np.asarray(self._backend.calculateEstimateVector(keys.V(j))),
        )

    def _read(self, k: int, t: float, stamp: float, *, merged: bool) -> Estimate:
        """The filtered estimate of node k, and node k's NavStates for the next prediction."""
        be = self._backend
        q, v = self._read_qv(k)
        node = self._nodes[k]
        node.q, node.v = q, v
        for u in self.units:
            node.poses[u] = be.calculateEstimatePose3(keys.X(u, k))
            node.velocities[u] = np.asarray(be.calculateEstimateVector(keys.W(u, k)))
            if self.config.use_imu:
                node.biases[u] = be.calculateEstimateConstantBias(keys.B(u, k))
        if not merged:
            for u in self.units:
                self._preintegrators[u].reset(t, node.biases[u])
        q_std = None
        if self.settings.filtered_std:
            q_std = np.sqrt(np.clip(np.diag(be.marginalCovariance(keys.Q(k))), 0.0, None))
        return Estimate(t=t, q=q, v=v, q_std=q_std, smoothed=False)

    def _release_smoothed(self, t_now: float) -> None:
        lag = self.settings.smoothed_lag_s
        while self._released < len(self._nodes) and self._nodes[self._released].t <= t_now - lag + 1e-9:
            j = self._released
            self._release(j, *self._read_qv(j))

    def _release(self, j: int, q: np.ndarray, v: np.ndarray) -> None:
        estimate = Estimate(t=self._nodes[j].t, q=q, v=v, smoothed=True)
        self._ready.append(estimate)
        self.smoothed_.append(estimate)
        self._released = j + 1

    # ------------------------------------------------------------------ end of stream
    def finish(self) -> Trajectory:
        """The trajectory so far: iSAM2's full smoothed solution, or the fixed-lag estimates."""
        n = len(self._nodes)
        if n == 0:
            raise ValueError("no camera frame with a marker of a known unit was pushed; nothing was estimated")
        Qs = np.empty((n, N_DOF))
        Vs = np.empty((n, N_DOF))
        if self.fixed_lag:
            current = self._backend.calculateEstimate()
            for j in range(n):
                if j in self._final:
                    Qs[j], Vs[j] = self._final[j]
                else:
                    Qs[j], Vs[j] = current.atVector(keys.Q(j)), current.atVector(keys.V(j))
        else:
            best = self._backend.calculateBestEstimate()
            for j in range(n):
                Qs[j], Vs[j] = best.atVector(keys.Q(j)), best.atVector(keys.V(j))
        t = np.array([node.t for node in self._nodes])
        filtered = {}
        for e in self.filtered_:
            filtered[e.t] = e.q  # a merged frame overwrites its node's earlier estimate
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
            "fixed_lag_s": self._smoother_lag() if self.fixed_lag else None,
            **self.counts_,
        }
        return Trajectory(t=t, q=Qs, v=Vs, method=self.method, diagnostics=diagnostics)


def _check_online_config(config: SmootherConfig, settings: OnlineSettings, fixed_lag: bool) -> None:
    if config.bracelet_variables:
        raise ConfigError(
            "bracelet_variables = true is supported by the batch smoother only; the online estimators use "
            "the calibrated bracelet transforms: set bracelet_variables = false"
        )
    if not config.use_motion_prior:
        raise ConfigError(
            "the online estimators need the motion prior (use_motion_prior = true); Fourier periodicity "
            "(use_fourier) is batch-only"
        )
    if fixed_lag and settings.smoothed_lag_s > config.lag_s:
        raise ConfigError(
            f"online.smoothed_lag_s ({settings.smoothed_lag_s}) must not exceed lag_s ({config.lag_s}): "
            "a node leaves the fixed-lag window after lag_s"
        )


# ============================================================================ estimators
class Isam2Smoother(Estimator):
    """Online incremental factor-graph smoother (iSAM2 over the whole history).

    Parameters
    ----------
    config : SmootherConfig, optional
        The factor families and weights shared with the batch smoother.
    online : OnlineSettings or dict, optional
        The online-only settings; by default ``config.online`` when the config has
        such a table, else the defaults.

    Notes
    -----
    Kaess et al., "iSAM2: Incremental smoothing and mapping using the Bayes tree",
    IJRR 2012.  The per-frame cost of a full-history iSAM2 grows with the trial: on
    60 s paper2021 sessions its CPU p95 per frame rose from about 7 ms in the first
    10 s to 27 ms in the last, and the process peaked at 4.4 GB
    (``scripts/results/bench_online.json``).  :class:`FixedLagSmoother` bounds both;
    use this one for short trials or when the full smoothed history is wanted.
    """

    name = "isam2"
    fixed_lag = False

    def __init__(self, config: SmootherConfig | None = None, online: OnlineSettings | dict | None = None) -> None:
        self.config = config if config is not None else SmootherConfig()
        if online is None:
            online = getattr(self.config, "online", None)
        self.settings = online if isinstance(online, OnlineSettings) else OnlineSettings.from_mapping(online)
        _check_online_config(self.config, self.settings, self.fixed_lag)

    def online(self, session) -> OnlineSmootherStream:
        """A streaming estimator for the subject, units and cameras of ``session``."""
        return OnlineSmootherStream(
            self.config, self.settings, session, fixed_lag=self.fixed_lag, method=self.name or type(self).name
        )

    def estimate(self, session) -> Trajectory:
        """Run the whole measurement stream through the online form; return the smoothed trajectory."""
        stream = self.online(session)
        for measurement in session.measurement_stream():
            stream.push(measurement)
        self.stream_ = stream
        self.trajectory_ = stream.finish()
        return self.trajectory_


class FixedLagSmoother(Isam2Smoother):
    """Online fixed-lag smoother (GTSAM ``IncrementalFixedLagSmoother``), bounded cost.

    Keeps ``SmootherConfig.lag_s`` (rounded up to whole blocks of
    ``OnlineSettings.marginalize_every_s``) of history and marginalises the rest, so
    the per-frame cost does not grow with the trial (CPU p95 about 5 ms in every 10 s
    block of 60 s paper2021 sessions on this 2-core machine,
    ``scripts/results/bench_online.json``).
    """

    name = "fixed-lag"
    fixed_lag = True
