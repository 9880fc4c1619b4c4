"""The one factor-graph problem every solver assembles: nodes, variables, factor bundles.

From a truth-free session input, its subject and a :class:`SmootherConfig`, a
:class:`Problem` answers, for any node k (docs/architecture.md, "The factor graph"):

- :meth:`Problem.node_values`: the problem's own variables at k, q_k, q̇_k and each
  unit's IMU NavState ``(X, W)`` (by forward kinematics of a guess);
- :meth:`Problem.variables`: the families' variables that start at k (biases,
  bracelet and camera transforms, phase and Fourier coefficients);
- :meth:`Problem.node`, :meth:`Problem.transition`, :meth:`Problem.anchor`: the
  bundles of factors on node k, between k and k+1, and at a problem's first node.

The batch smoother (:mod:`gaitsam.estimators.smoother`) asks for a window of nodes at
once; the online solvers (:mod:`gaitsam.estimators.incremental`) ask node by node as
measurements arrive.  Both hand the same families the same questions, so every
family exists offline and online.  The data a family reads come through small
accessors (the node times, the observations of a node, the preintegrated IMU of an
interval), which the batch fills from the whole session and the online solvers from
the stream.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gtsam
import numpy as np
import pinocchio as pin

from gaitsam.conventions import N_DOF, TRANSLATION_INDICES, UNIT_NAMES
from gaitsam.estimators.config import SmootherConfig
from gaitsam.estimators.initial import InitialTrajectory
from gaitsam.estimators.nodes import NodeTable, node_table
from gaitsam.factors import keys
from gaitsam.factors.adapter import Bundle
from gaitsam.factors.bracelet import BraceletFamily
from gaitsam.factors.camera import CameraFamily
from gaitsam.factors.fourier import FourierFamily
from gaitsam.factors.imu import ImuFamily, ImuSegments
from gaitsam.factors.kinematic import LinkFamily
from gaitsam.factors.marker import MarkerFamily, MarkerGeometry, MarkerRows
from gaitsam.factors.priors import KneeLimitFamily, MeanAngleFamily, MotionFamily, vector_prior
from gaitsam.factors.stance import StanceFamily
from gaitsam.model import LowerLimbModel

_LOCAL = pin.ReferenceFrame.LOCAL

FIRST_Q_SIGMA_DEG = 10.0
FIRST_Q_SIGMA_M = 0.05
"""Weak prior on q at a problem's first node around its initial guess: the gauge of a
window whose first node sees few units (and of a session without markers)."""
FIRST_V_SIGMA = 10.0
"""Weak prior on q̇ at a problem's first node: without it the first update is indeterminate."""


class Problem:
    """Families and data of one session's factor graph.

    Parameters
    ----------
    config : SmootherConfig
    subject : gaitsam.subject.Subject
    units : sequence of str
        Units with a subject placement, in :data:`UNIT_NAMES` order.
    imu_units : sequence of str
        Units with IMU samples.
    cameras : dict of str to (4, 4) array or None
        Calibrated camera poses.
    times : indexable of float
        Node times (an array offline, a growing list online).
    observations_at : callable
        ``k → [(MarkerRows, rows, dt), ...]``.
    preintegrated : callable
        ``(unit, k, t0, t1) → PreintegratedImuMeasurements or None``.
    samples : callable
        ``(unit, t0, t1) → (acc, gyro)``: a unit's IMU samples in a time span.
    belt_speed : float or None
        The treadmill's belt speed (m/s); None overground.
    node_rate_hz : float
        Mean node rate (scales c1).
    origin_s : float
        Time of block 0 of the slowly varying variables.
    model : LowerLimbModel, optional

    Attributes
    ----------
    families : list of gaitsam.factors.family.Family
        In the order their bundles are assembled.
    marker, imu, fourier, bracelet, camera : families or None
    """

    def __init__(
        self,
        config: SmootherConfig,
        subject,
        units: Sequence[str],
        imu_units: Sequence[str],
        cameras: dict,
        times,
        observations_at: Callable,
        preintegrated: Callable,
        samples: Callable,
        belt_speed: float | None,
        *,
        node_rate_hz: float,
        origin_s: float,
        model: LowerLimbModel | None = None,
    ) -> None:
        cfg = config
        self.config = config
        self.model = model if model is not None else LowerLimbModel(subject)
        self.units = tuple(units)
        self.imu_units = tuple(imu_units) if cfg.imu.enabled else ()
        self.times = times
        self.observations_at = observations_at
        placements = subject.units
        self.bracelet = (
            BraceletFamily(cfg.bracelet, placements, self.units, times, origin_s) if cfg.bracelet.variables else None
        )
        self.camera = CameraFamily(cfg.camera, cameras, times, origin_s) if cfg.camera.variables else None
        self.marker = MarkerFamily(
            cfg.marker,
            observations_at,
            self.units,
            shift_to_node=cfg.nodes.shift_observations,
            bracelet=self.bracelet,
            camera=self.camera,
            angular_velocity=self.unit_angular_velocity,
        )
        self.imu = ImuFamily(cfg.imu, self.imu_units, times, preintegrated) if self.imu_units else None
        self.fourier = FourierFamily(cfg.fourier, times, origin_s) if cfg.fourier.enabled else None
        families = [
            self.marker,
            self.bracelet,
            self.camera,
            self.imu,
            LinkFamily(cfg.link, self.model, self.units),
            MeanAngleFamily(cfg.mean_angle, node_rate_hz) if cfg.mean_angle.enabled else None,
            KneeLimitFamily(cfg.knee_limit) if cfg.knee_limit.enabled else None,
            MotionFamily(cfg.motion, times) if cfg.motion.enabled else None,
            self.fourier,
            StanceFamily(cfg.stance, self.imu_units, times, samples, belt_speed) if cfg.stance.enabled else None,
        ]
        self.families = [f for f in families if f is not None]
        self.initial = InitialTrajectory(self.model, self.units, placements, observations_at, cfg.knee_limit.limit_deg)
        self._fids = [self.model.frame_id(f"{u}_imu") for u in self.units]

    # ------------------------------------------------------------------ variables
    def node_values(self, k: int, q: np.ndarray, v: np.ndarray) -> dict:
        """q_k, q̇_k and every unit's NavState ``(X, W)`` at FK of ``(q, q̇)``."""
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        mdl, data = self.model.model, self.model.data
        pin.forwardKinematics(mdl, data, self.model.to_pin(q), self.model.to_pin(v))
        out = {keys.Q(k): q, keys.V(k): v}
        for u, fid in zip(self.units, self._fids):
            oMf = pin.updateFramePlacement(mdl, data, fid)
            out[keys.X(u, k)] = gtsam.Pose3(gtsam.Rot3(oMf.rotation), oMf.translation)
            out[keys.W(u, k)] = oMf.rotation @ pin.getFrameVelocity(mdl, data, fid, _LOCAL).linear
        return out

    def variables(self, k: int, values, first: bool = False) -> dict:
        """The families' variables that start at node k (every one node k uses when ``first``)."""
        out: dict = {}
        for family in self.families:
            out.update(family.variables(k, values, first))
        return out

    def unit_angular_velocity(self, values: gtsam.Values, unit: str, k: int) -> np.ndarray:
        """Body angular velocity (IMU frame) of ``unit`` at node k from (q, q̇) in ``values``."""
        mdl, data = self.model.model, self.model.data
        q, v = values.atVector(keys.Q(k)), values.atVector(keys.V(k))
        pin.forwardKinematics(mdl, data, self.model.to_pin(q), self.model.to_pin(v))
        return pin.getFrameVelocity(mdl, data, self.model.frame_id(f"{unit}_imu"), _LOCAL).angular.copy()

    # ------------------------------------------------------------------ bundles
    def node(self, k: int, values) -> Bundle:
        """Every family's factors on node k."""
        out = Bundle()
        for family in self.families:
            out.extend(family.node(k, values))
        return out

    def nodes(self, k0: int, k1: int, values) -> list[Bundle]:
        """:meth:`node` for nodes ``[k0, k1)`` (families that can do a window at once do)."""
        out = [Bundle() for _ in range(k0, k1)]
        for family in self.families:
            for bundle, part in zip(out, family.nodes(k0, k1, values)):
                bundle.extend(part)
        return out

    def transition(self, k: int, values) -> Bundle:
        """Every family's factors between nodes k and k+1."""
        out = Bundle()
        for family in self.families:
            out.extend(family.transition(k, values))
        return out

    def anchor(self, k0: int, values) -> Bundle:
        """The gauge of a problem whose first node is k0: weak priors on q and q̇ at their
        guess in ``values``, and every family's anchor (bias and calibration priors...)."""
        q0, v0 = values.atVector(keys.Q(k0)), values.atVector(keys.V(k0))
        q_sigma = np.full(N_DOF, np.deg2rad(FIRST_Q_SIGMA_DEG))
        q_sigma[TRANSLATION_INDICES] = FIRST_Q_SIGMA_M
        out = Bundle(factors=[vector_prior(keys.Q(k0), q0, q_sigma), vector_prior(keys.V(k0), v0, FIRST_V_SIGMA)])
        for family in self.families:
            out.extend(family.anchor(k0, values))
        return out

    def is_series_key(self, key: int) -> bool:
        """True for a variable of the Fourier series (phase, coefficients)."""
        return chr(gtsam.Symbol(key).chr()) in "pc"


def session_units(session, *, streaming: bool = False) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Units with a placement (in :data:`UNIT_NAMES` order) and those of them with an IMU.

    Offline, a unit has an IMU when its stream holds samples; ``streaming``, when the
    session declares its stream (a live session's header has no samples yet).
    """
    units = tuple(u for u in UNIT_NAMES if u in session.subject.units)
    imu_units = tuple(u for u in units if u in session.imu and (streaming or len(session.imu[u]) > 1))
    return units, imu_units


class OfflineData:
    """A whole session's data as the problem's accessors: nodes, observations, IMU.

    Parameters
    ----------
    session : gaitsam.session.SessionInput
        Only its subject, IMU streams, marker observations, camera poses and clock
        offset are read.
    config : SmootherConfig

    Attributes
    ----------
    nodes : NodeTable
    rows : MarkerRows
    """

    def __init__(self, session, config: SmootherConfig) -> None:
        self.units, self.imu_units = session_units(session)
        offset = float(session.imu_to_camera_offset or 0.0)
        span = None
        if self.imu_units:
            span = (
                max(float(session.imu[u].t[0]) for u in self.imu_units) + offset,
                min(float(session.imu[u].t[-1]) for u in self.imu_units) + offset,
            )
        self.nodes: NodeTable = node_table(session.markers, config.nodes, span)
        markers = session.markers
        gyro = np.full((len(markers), 3), np.nan)
        for u in self.imu_units:
            rows = markers.unit == u
            stream = session.imu[u]
            for axis in range(3):
                gyro[rows, axis] = np.interp(markers.t[rows], stream.t + offset, stream.gyro[:, axis])
        geometry = MarkerGeometry(session.subject.units, self.units)
        self.rows = MarkerRows(markers, geometry, config.marker.noise(), session.cameras or {}, gyro)
        self._segments = {
            u: ImuSegments(session.imu[u].t + offset, session.imu[u].acc, session.imu[u].gyro, config.imu.max_gap_s)
            for u in self.imu_units
        }
        self._params = config.imu.preintegration_params()
        self._bias = gtsam.imuBias.ConstantBias()

    def observations_at(self, k: int) -> list:
        rows = self.nodes.rows[k]
        if rows.size == 0:
            return []
        return [(self.rows, rows, self.nodes.t[k] - self.rows.t[rows])]

    def preintegrated(self, unit: str, k: int, t0: float, t1: float):
        return self._segments[unit].preintegrate(self._params, self._bias, t0, t1)

    def samples(self, unit: str, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        segments = self._segments[unit]
        i0, i1 = np.searchsorted(segments.t, [t0, t1], side="left")
        return segments.acc[i0:i1], segments.gyro[i0:i1]


def offline_problem(
    session, config: SmootherConfig, model: LowerLimbModel | None = None
) -> tuple[Problem, OfflineData]:
    """The problem of a whole session, and its data."""
    data = OfflineData(session, config)
    problem = Problem(
        config,
        session.subject,
        data.units,
        data.imu_units,
        session.cameras or {},
        data.nodes.t,
        data.observations_at,
        data.preintegrated,
        data.samples,
        session.belt_speed,
        node_rate_hz=data.nodes.rate_hz(),
        origin_s=float(data.nodes.t[0]),
        model=model,
    )
    return problem, data
