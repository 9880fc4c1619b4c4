"""Marker pose family: one ArUco marker, seen by one camera in one frame.

The observation ``z = w_T_m`` (marker ``m`` of unit ``u``) is explained by the unit's
IMU-frame pose ``X = w_T_imu`` through the bracelet geometry
``imu_T_m = (v_T_imu)⁻¹ · v_T_m`` (paper Fig. 3, Eq. 2).  The error lives on SE(3):

    e = Log( z⁻¹ · X · imu_T_m )          (GTSAM [ω; v] order, in the marker frame)

Three forms, chosen by what is a variable:

- **everything calibrated** (default): ``imu_T_m`` and the camera are constants, so
  the factor is GTSAM's built-in robust ``PriorFactorPose3`` on ``X`` with measurement
  ``z · imu_T_m⁻¹``.  A noise ``z = T_m · Exp(n)``, ``n ~ N(0, Σ)`` in the marker frame,
  becomes ``X · Exp(Ad(imu_T_m) n)``, so its covariance is ``Ad Σ Adᵀ``;
- **bracelet as variables** (:mod:`gaitsam.factors.bracelet`, the paper's c2 with
  calibration uncertainty): ``imu_T_m = imu_T_v · M`` with ``M = v_T_m`` a variable;
- **camera as a variable** (:mod:`gaitsam.factors.camera`): ``z = C · c_T_m`` with
  ``C = w_T_camera`` a variable and ``c_T_m`` the observation in the camera frame.

The last two are one :class:`MarkerResidual` on ``(X[, M][, C])``.  Either way the
side markers stand in for an occluded central marker, and a robust kernel (Huber or
Cauchy) absorbs outliers and planar-pose (IPPE) flips, which are also resolved
against the prediction (:func:`choose_ippe_solutions`).  Quality fields scale the
noise (:meth:`MarkerNoise.covariances`).

Observations of several cameras can share a node (frames a few ms apart,
``nodes.merge_tolerance_s``); each is then moved from its own time to the node's with
the unit's twist (:meth:`MarkerRows.at_node_time`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.config import check_bool, check_choice, check_count, check_positive_fields
from gaitsam.conventions import pose_from_position_quat

from . import keys
from .adapter import Bundle, Residual
from .family import Family
from .geometry import pose_adjoints, pose_logmap, relative_poses

ROBUST_KERNELS = ("huber", "cauchy", "none")


# ============================================================================ config
@dataclass(frozen=True)
class MarkerNoise:
    """The noise of one marker pose observation, in SI units: what every consumer uses.

    Attributes
    ----------
    rotation_sigma : float
        rad, per axis, at the reference reprojection error.
    position_sigma : float
        m, per axis across the camera ray.
    reference_reproj_px : float
        RMS reprojection error at which the base noise holds; larger errors scale it.
    depth_factor : float
        Position noise along the camera ray relative to across it.
    """

    rotation_sigma: float
    position_sigma: float
    reference_reproj_px: float
    depth_factor: float

    def covariances(
        self, reproj_error: np.ndarray, w_T_marker: np.ndarray, camera_position: np.ndarray | None = None
    ) -> np.ndarray:
        """Covariances (N, 6, 6) in each marker's frame ([ω; v]) of N observations.

        The base standard deviations grow with the RMS reprojection error
        (``× max(1, reproj / reference)``); where the camera position is known
        (``camera_position`` (N, 3), NaN rows where not), the position noise along the
        camera ray is ``depth_factor`` times the lateral one (a monocular planar pose
        is weakest in depth).
        """
        return self._noise(reproj_error, w_T_marker, camera_position, information=False)

    def informations(
        self, reproj_error: np.ndarray, w_T_marker: np.ndarray, camera_position: np.ndarray | None = None
    ) -> np.ndarray:
        """The inverses of :meth:`covariances`, in closed form (Sherman–Morrison on the ray)."""
        return self._noise(reproj_error, w_T_marker, camera_position, information=True)

    def _noise(self, reproj_error, w_T_marker, camera_position, *, information: bool) -> np.ndarray:
        # Σ_pos = s² (I + c u uᵀ) in the marker frame, u the camera ray there and
        # c = depth² − 1; its inverse is (I − c/(1 + c) u uᵀ) / s².
        w_T_marker = np.asarray(w_T_marker, dtype=float)
        n = w_T_marker.shape[0]
        reproj = np.asarray(reproj_error, dtype=float).reshape(n)
        scale = np.ones(n)
        if self.reference_reproj_px > 0:
            ok = np.isfinite(reproj)
            scale[ok] = np.maximum(1.0, reproj[ok] / self.reference_reproj_px)
        rotation = (scale * self.rotation_sigma) ** 2
        lateral = (scale * self.position_sigma) ** 2
        out = np.zeros((n, 6, 6))
        diagonal = np.arange(3)
        out[:, diagonal, diagonal] = (1.0 / rotation if information else rotation)[:, None]
        out[:, 3 + diagonal, 3 + diagonal] = (1.0 / lateral if information else lateral)[:, None]
        if camera_position is not None:
            ray = w_T_marker[:, :3, 3] - np.asarray(camera_position, dtype=float)
            norm = np.linalg.norm(ray, axis=1, keepdims=True)
            known = np.all(np.isfinite(ray), axis=1) & (norm[:, 0] > 1e-9)
            ray = np.where(known[:, None], ray / np.where(norm > 1e-9, norm, 1.0), 0.0)
            u = np.einsum("nji,nj->ni", w_T_marker[:, :3, :3], ray)  # the ray in the marker frame
            c = self.depth_factor**2 - 1.0
            weight = -c / (1.0 + c) / lateral if information else c * lateral
            out[:, 3:, 3:] += weight[:, None, None] * (u[:, :, None] * u[:, None, :])
        return out


@dataclass
class MarkerConfig:
    """``[marker]``: the marker pose family.

    Attributes
    ----------
    rotation_sigma_deg, position_sigma_m
        Base noise of one marker pose observation (marker frame).
    reference_reproj_px
        Reprojection error at which the base noise holds; larger errors scale it.
    depth_factor
        Position noise along the camera ray relative to across it (camera pose known).
    kernel, kernel_threshold
        Robust kernel (``huber``, ``cauchy``, ``none``) and its whitened threshold.
    resolve_flips, flip_passes
        Choose, per observation, the planar-pose solution (main or IPPE alternative)
        that fits the prediction: the initial guess in the first pass (overriding the
        main solution only when it is implausible), then the previous pass's smoothed
        estimate (``flip_passes`` ≥ 2 re-solves with the re-chosen observations; batch
        only).  With the Cauchy kernel a second pass changed nothing on paper2021
        (4.61° vs 4.62°, also with 10 % extra flips) and costs 40 %, so the default is one.
    """

    rotation_sigma_deg: float = 3.0
    position_sigma_m: float = 0.003
    reference_reproj_px: float = 0.15
    depth_factor: float = 4.0
    kernel: str = "cauchy"
    kernel_threshold: float = 1.0
    resolve_flips: bool = True
    flip_passes: int = 1

    def __post_init__(self) -> None:
        check_positive_fields(
            self,
            ("rotation_sigma_deg", "position_sigma_m", "reference_reproj_px", "depth_factor", "kernel_threshold"),
            "marker.",
        )
        check_choice("marker.kernel", self.kernel, ROBUST_KERNELS)
        check_bool("marker.resolve_flips", self.resolve_flips)
        check_count("marker.flip_passes", self.flip_passes)

    def noise(self) -> MarkerNoise:
        """The section in SI units (the one conversion of the marker sigmas)."""
        return MarkerNoise(
            rotation_sigma=float(np.deg2rad(self.rotation_sigma_deg)),
            position_sigma=float(self.position_sigma_m),
            reference_reproj_px=float(self.reference_reproj_px),
            depth_factor=float(self.depth_factor),
        )


def robust_noise(covariance: np.ndarray, kernel: str = "huber", threshold: float = 1.345) -> gtsam.noiseModel.Base:
    """A Gaussian noise of ``covariance`` wrapped in a robust M-estimator (``none``: plain Gaussian)."""
    gaussian = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    if kernel == "none":
        return gaussian
    if kernel == "huber":
        m_estimator = gtsam.noiseModel.mEstimator.Huber.Create(threshold)
    elif kernel == "cauchy":
        m_estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(threshold)
    else:
        raise ValueError(f"unknown robust kernel {kernel!r}; choose one of {ROBUST_KERNELS}")
    return gtsam.noiseModel.Robust.Create(m_estimator, gaussian)


# ============================================================================ flips
def choose_ippe_solutions(
    main: np.ndarray,
    alternative: np.ndarray,
    predicted: np.ndarray,
    information: np.ndarray,
    *,
    gate: float = 22.5,
    margin: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pick, per observation, the planar-pose solution (main or IPPE alternative) that fits a prediction.

    Distances are squared Mahalanobis norms of ``Log(z⁻¹ · predicted)`` under the
    observation's covariance (``information`` (N, 6, 6) is its inverse).  The
    alternative replaces the main solution only when the main one is implausible
    (beyond ``gate``, χ²₆ at 99.9 %) and the alternative is ``margin`` times closer: a
    poor prediction must not flip good observations.  ``main``, ``alternative`` and
    ``predicted`` are (N, 4, 4); a NaN alternative or prediction keeps the main
    solution.  Returns ``(w_T_marker (N, 4, 4), flipped (N,))``.
    """
    main = np.asarray(main, dtype=float)
    alternative = np.asarray(alternative, dtype=float)
    predicted = np.asarray(predicted, dtype=float)
    n = main.shape[0]
    usable = np.all(np.isfinite(alternative.reshape(n, -1)), axis=1) & np.all(
        np.isfinite(predicted.reshape(n, -1)), axis=1
    )
    flipped = np.zeros(n, dtype=bool)
    if np.any(usable):
        info = np.asarray(information, dtype=float)[usable]
        P = predicted[usable]

        # Both solutions in one vectorised pass: online, N is a frame's few markers and the
        # cost is numpy's per-call overhead, not arithmetic.
        m = int(np.count_nonzero(usable))
        e = pose_logmap(relative_poses(np.concatenate([main[usable], alternative[usable]]), np.concatenate([P, P])))
        d = np.einsum("ni,nij,nj->n", e, np.concatenate([info, info]), e)
        d_main, d_alt = d[:m], d[m:]
        flipped[usable] = (d_main > gate) & (margin * d_alt < d_main)
    return np.where(flipped[:, None, None], alternative, main), flipped


# ============================================================================ residual
class MarkerResidual(Residual):
    """``Log((C · c_T_m)⁻¹ · X · imu_T_v · M)`` with any of ``M`` (bracelet), ``C`` (camera) variable.

    Parameters
    ----------
    x_key : int
        The unit's IMU pose ``X``.
    measured : (4, 4) array
        ``w_T_m`` when the camera is fixed, ``c_T_m`` (camera frame) when ``camera_key`` is given.
    imu_T_v : (4, 4) array
        The unit (central marker) frame in the IMU frame; with ``bracelet_key`` None,
        ``imu_T_m`` itself.
    noise : gtsam noise model (6)
        In the marker frame.
    bracelet_key, camera_key : int or None
    """

    __slots__ = ("_bracelet", "_camera", "_imu_T_v", "_measured")

    def __init__(self, x_key, measured, imu_T_v, noise, *, bracelet_key=None, camera_key=None) -> None:
        keys_ = [x_key] + [k for k in (bracelet_key, camera_key) if k is not None]
        super().__init__(keys_, noise)
        self._bracelet = bracelet_key is not None
        self._camera = camera_key is not None
        self._measured = gtsam.Pose3(np.asarray(measured, dtype=float))
        self._imu_T_v = gtsam.Pose3(np.asarray(imu_T_v, dtype=float))

    def evaluate(self, values, jacobians=False):
        X = values.atPose3(self.keys[0])
        i = 1
        if self._bracelet:
            M = values.atPose3(self.keys[i])
            i += 1
        if not jacobians:
            imu_T_m = self._imu_T_v.compose(M) if self._bracelet else self._imu_T_v
            z = values.atPose3(self.keys[i]).compose(self._measured) if self._camera else self._measured
            return gtsam.Pose3.Logmap(z.between(X.compose(imu_T_m))), None
        H_M = None
        if self._bracelet:
            H_M = np.zeros((6, 6), order="F")
            imu_T_m = self._imu_T_v.compose(M, np.zeros((6, 6), order="F"), H_M)
        else:
            imu_T_m = self._imu_T_v
        H_X, H_A = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        predicted = X.compose(imu_T_m, H_X, H_A)
        H_C = None
        if self._camera:
            H_C = np.zeros((6, 6), order="F")
            z = values.atPose3(self.keys[i]).compose(self._measured, H_C, np.zeros((6, 6), order="F"))
        else:
            z = self._measured
        H_z, H_p = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        E = z.between(predicted, H_z, H_p)
        H_log = np.zeros((6, 6), order="F")
        e = gtsam.Pose3.Logmap(E, H_log)
        J_p = H_log @ H_p
        out = [J_p @ H_X]
        if self._bracelet:
            out.append(J_p @ H_A @ H_M)
        if self._camera:
            out.append(H_log @ H_z @ H_C)
        return e, out


# ============================================================================ observations
class MarkerGeometry:
    """The bracelet geometry of every (unit, role), computed once per subject.

    Parameters
    ----------
    placements : dict of str to gaitsam.subject.UnitPlacement
    units : sequence of str
        Units of the problem, in key order.

    Attributes
    ----------
    unit_T_imu, imu_T_m, m_T_imu, adjoint : (3·U, 4, 4) / (3·U, 6, 6) arrays
        Per slot ``3·unit + role`` (roles in :data:`~gaitsam.conventions.MARKER_ROLES`
        order); NaN for a unit without a placement.
    """

    def __init__(self, placements, units) -> None:
        from gaitsam.conventions import MARKER_ROLES

        self.units = tuple(units)
        self.roles = tuple(MARKER_ROLES)
        n = 3 * len(self.units)
        self.unit_T_imu = np.full((n, 4, 4), np.nan)
        self.imu_T_m = np.full((n, 4, 4), np.nan)
        for i, u in enumerate(self.units):
            if u not in placements:
                continue
            unit_T_imu = np.asarray(placements[u].unit_T_imu, dtype=float)
            for r, role in enumerate(self.roles):
                self.unit_T_imu[3 * i + r] = unit_T_imu
                self.imu_T_m[3 * i + r] = np.linalg.inv(unit_T_imu) @ np.asarray(placements[u].unit_T_marker(role))
        self.known = np.all(np.isfinite(self.imu_T_m.reshape(n, -1)), axis=1)
        self.m_T_imu = np.full_like(self.imu_T_m, np.nan)
        self.m_T_imu[self.known] = np.linalg.inv(self.imu_T_m[self.known])
        self.adjoint = np.zeros((n, 6, 6))
        self.adjoint[self.known] = pose_adjoints(self.imu_T_m[self.known])
        self._unit = {u: i for i, u in enumerate(self.units)}
        self._role = {r: i for i, r in enumerate(self.roles)}

    def slots(self, unit: np.ndarray, role: np.ndarray) -> np.ndarray:
        """Slot of each (unit, role) row, −1 where the unit or role is unknown."""
        u = np.array([self._unit.get(str(x), -1) for x in unit], dtype=np.int64)
        r = np.array([self._role.get(str(x), -1) for x in role], dtype=np.int64)
        out = 3 * u + r
        out[(u < 0) | (r < 0)] = -1
        return out


class MarkerRows:
    """A table of marker observations prepared for the family: poses, alternatives, noise.

    Everything that depends on one row alone is computed once, vectorised: both
    planar-pose solutions as marker and as IMU poses (through the bracelet
    calibration), their covariances in the marker and in the IMU frame, the
    information for the flip choice.

    Parameters
    ----------
    observations : gaitsam.session.MarkerObservations
    geometry : MarkerGeometry
    noise : MarkerNoise
    cameras : dict of str to (4, 4) array or None
        Calibrated camera poses (depth-weighted noise, camera variables).
    gyro : (N, 3) array, optional
        Gyroscope of the row's unit at the row's time, on the camera clock (IMU
        frame); NaN rows where unknown.  Moves observations to their node's time.
    """

    def __init__(self, observations, geometry: MarkerGeometry, noise: MarkerNoise, cameras=None, gyro=None) -> None:
        m = observations
        n = len(m)
        self.t = m.t
        self.camera = np.asarray(m.camera).astype(str)
        self.role = np.asarray(m.role).astype(str)
        slot = geometry.slots(m.unit, m.role)
        self.usable = slot >= 0
        self.usable[self.usable] = geometry.known[slot[self.usable]]
        self.unit = np.where(self.usable, slot // 3, -1)
        safe = np.where(self.usable, slot, 0)
        self.unit_T_imu = np.where(self.usable[:, None, None], geometry.unit_T_imu[safe], np.nan)
        self.imu_T_m = np.where(self.usable[:, None, None], geometry.imu_T_m[safe], np.nan)
        m_T_imu = np.where(self.usable[:, None, None], geometry.m_T_imu[safe], np.nan)
        adjoint = np.where(self.usable[:, None, None], geometry.adjoint[safe], 0.0)
        self.pose = m.poses()
        has_alt = np.all(np.isfinite(m.alt_position), axis=1) & np.all(np.isfinite(m.alt_quaternion), axis=1)
        self.alt = np.full_like(self.pose, np.nan)
        if np.any(has_alt):
            self.alt[has_alt] = pose_from_position_quat(m.alt_position[has_alt], m.alt_quaternion[has_alt])
        camera_position = np.full((n, 3), np.nan)
        for name, w_T_camera in (cameras or {}).items():
            if w_T_camera is not None:
                camera_position[self.camera == name] = np.asarray(w_T_camera)[:3, 3]
        self.cov = noise.covariances(m.reproj_error, self.pose, camera_position)
        self.cov_alt = self.cov.copy()
        if np.any(has_alt):
            alt_reproj = np.where(np.isfinite(m.alt_reproj_error), m.alt_reproj_error, m.reproj_error)
            self.cov_alt[has_alt] = noise.covariances(alt_reproj[has_alt], self.alt[has_alt], camera_position[has_alt])
        self.info = noise.informations(m.reproj_error, self.pose, camera_position)
        self.imu = self.pose @ m_T_imu
        self.imu_alt = self.alt @ m_T_imu
        adjoint_t = np.swapaxes(adjoint, 1, 2)
        self.cov_imu = adjoint @ self.cov @ adjoint_t
        self.cov_imu_alt = adjoint @ self.cov_alt @ adjoint_t
        self.gyro = np.full((n, 3), np.nan) if gyro is None else np.asarray(gyro, dtype=float).reshape(n, 3)

    def __len__(self) -> int:
        return self.t.size

    def resolve(
        self, rows: np.ndarray, predicted_imu: np.ndarray | None, *, trusted: bool = False, resolve_flips: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """The chosen solution of each row: ``(flipped (N,), w_T_imu (N, 4, 4))``.

        ``predicted_imu`` (N, 4, 4; NaN rows: no prediction) is each row's predicted
        ``w_T_imu``.  A ``trusted`` prediction (a smoothed estimate) picks whichever
        solution fits it better; an untrusted one (an initial guess, an IMU
        prediction) overrides the main solution only when it is implausible and the
        alternative far better (:func:`choose_ippe_solutions`).
        """
        rows = np.asarray(rows, dtype=np.int64)
        flipped = np.zeros(rows.size, dtype=bool)
        if resolve_flips and predicted_imu is not None and rows.size:
            predicted_marker = predicted_imu @ self.imu_T_m[rows]
            options = dict(gate=0.0, margin=1.0) if trusted else {}
            _, flipped = choose_ippe_solutions(
                self.pose[rows], self.alt[rows], predicted_marker, self.info[rows], **options
            )
        return flipped, np.where(flipped[:, None, None], self.imu_alt[rows], self.imu[rows])

    def at_node_time(
        self, rows: np.ndarray, dt: np.ndarray, imu_pose: np.ndarray, velocity: np.ndarray, omega: np.ndarray
    ) -> np.ndarray:
        """Observed ``w_T_imu`` (N, 4, 4) moved by ``dt`` (node time − observation time).

        Over Δ the unit moves by its body twist, ``T(t + Δ) ≈ T(t) · Exp(Δ [ω; Rᵀ v])``:
        ω the gyroscope (IMU frame), v the unit's world velocity at the node.  First
        order in Δ, which at Δ ≤ 4 ms leaves under 0.1 mm and 0.01° for gait's
        accelerations.
        """
        moving = np.abs(dt) > 1e-6
        if not np.any(moving):
            return imu_pose
        out = imu_pose.copy()
        R = out[moving, :3, :3]
        out[moving, :3, :3] = R @ Rotation.from_rotvec(omega[moving] * dt[moving, None]).as_matrix()
        out[moving, :3, 3] += velocity[moving] * dt[moving, None]
        return out


# ============================================================================ family
class MarkerFamily(Family):
    """Marker pose factors of every observation at a node.

    Parameters
    ----------
    config : MarkerConfig
    observations_at : callable
        ``k → [(MarkerRows, rows, dt), ...]``: the observations of node k, with each
        row's time offset to the node (node time − observation time).
    units : sequence of str
        Units in key order (the rows' unit indices).
    shift_to_node : bool
        Move observations to their node's time (:meth:`MarkerRows.at_node_time`).
    bracelet, camera : optional families
        :class:`~gaitsam.factors.bracelet.BraceletFamily` and
        :class:`~gaitsam.factors.camera.CameraFamily` when those transforms are variables.
    angular_velocity : callable, optional
        ``(values, unit, k) → ω`` (IMU frame), for rows without a gyroscope sample.

    Attributes
    ----------
    flips_resolved : int
        Observations whose IPPE alternative replaced the main solution so far.
    trusted : bool
        The values the family is given are a smoothed estimate (flips are then
        re-chosen freely), not a guess.
    """

    name = "marker"

    def __init__(
        self,
        config: MarkerConfig,
        observations_at: Callable,
        units: Sequence[str],
        *,
        shift_to_node: bool = True,
        bracelet=None,
        camera=None,
        angular_velocity: Callable | None = None,
    ) -> None:
        self.config = config
        self.observations_at = observations_at
        self.units = tuple(units)
        self.shift_to_node = shift_to_node
        self.bracelet = bracelet
        self.camera = camera
        self.angular_velocity = angular_velocity
        self.flips_resolved = 0
        self.trusted = False

    def node(self, k: int, values) -> Bundle:
        return self.nodes(k, k + 1, values)[0]

    def nodes(self, k0: int, k1: int, values) -> list[Bundle]:
        """Every node's marker factors, the flips and time shifts of the window at once."""
        out = [Bundle() for _ in range(k0, k1)]
        for table, groups in _by_table(k0, k1, self.observations_at):
            self._add_factors(table, groups, values, out, k0)
        return out

    def group_factors(self, k: int, group: tuple, values) -> Bundle:
        """The factors of one group ``(MarkerRows, rows, dt)`` of node k's observations."""
        out = [Bundle()]
        table, rows, dt = group
        self._add_factors(table, [(k, np.asarray(rows, dtype=np.int64), np.asarray(dt, dtype=float))], values, out, k)
        return out[0]

    def _add_factors(self, table: MarkerRows, groups: list, values, out: list[Bundle], k0: int) -> None:
        cfg = self.config
        node = np.concatenate([np.full(rows.size, k, dtype=np.int64) for k, rows, _ in groups])
        rows = np.concatenate([rows for _, rows, _ in groups])
        dt = np.concatenate([d for _, _, d in groups])
        keep = table.usable[rows]
        node, rows, dt = node[keep], rows[keep], dt[keep]
        if rows.size == 0:
            return
        unit = table.unit[rows]
        x_keys = [keys.X(self.units[u], int(k)) for u, k in zip(unit, node)]
        predicted = None
        if cfg.resolve_flips:
            predicted = np.stack([values.atPose3(key).matrix() for key in x_keys])
        flipped, imu_pose = table.resolve(rows, predicted, trusted=self.trusted, resolve_flips=cfg.resolve_flips)
        self.flips_resolved += int(np.count_nonzero(flipped))
        if self.shift_to_node:
            velocity = np.stack([values.atVector(keys.W(self.units[u], int(k))) for u, k in zip(unit, node)])
            omega = table.gyro[rows].copy()
            missing = ~np.all(np.isfinite(omega), axis=1) & (np.abs(dt) > 1e-6)
            if np.any(missing) and self.angular_velocity is not None:
                omega[missing] = [
                    self.angular_velocity(values, self.units[unit[i]], int(node[i])) for i in np.flatnonzero(missing)
                ]
            omega[~np.all(np.isfinite(omega), axis=1)] = 0.0
            imu_pose = table.at_node_time(rows, dt, imu_pose, velocity, omega)
        cov_imu = np.where(flipped[:, None, None], table.cov_imu_alt[rows], table.cov_imu[rows])
        for i, r in enumerate(rows):
            k = int(node[i])
            bundle = out[k - k0]
            u = self.units[unit[i]]
            role = str(table.role[r])
            bracelet_key = self.bracelet.key(u, role, k) if self.bracelet is not None else None
            camera_key = self.camera.key(str(table.camera[r]), k) if self.camera is not None else None
            if bracelet_key is None and camera_key is None:
                noise = robust_noise(cov_imu[i], cfg.kernel, cfg.kernel_threshold)
                bundle.factors.append(gtsam.PriorFactorPose3(x_keys[i], gtsam.Pose3(imu_pose[i]), noise))
                continue
            w_T_m = imu_pose[i] @ table.imu_T_m[r]
            cov = table.cov_alt[r] if flipped[i] else table.cov[r]
            imu_T_v = np.linalg.inv(table.unit_T_imu[r]) if bracelet_key is not None else table.imu_T_m[r]
            measured = w_T_m if camera_key is None else self.camera.in_camera_frame(str(table.camera[r]), w_T_m)
            bundle.residuals.append(
                MarkerResidual(
                    x_keys[i],
                    measured,
                    imu_T_v,
                    robust_noise(cov, cfg.kernel, cfg.kernel_threshold),
                    bracelet_key=bracelet_key,
                    camera_key=camera_key,
                )
            )


def _by_table(k0: int, k1: int, observations_at: Callable) -> list:
    """The observations of nodes ``[k0, k1)`` grouped by their :class:`MarkerRows` table."""
    tables: dict[int, tuple] = {}
    for k in range(k0, k1):
        for table, rows, dt in observations_at(k):
            entry = tables.setdefault(id(table), (table, []))
            entry[1].append((k, np.asarray(rows, dtype=np.int64), np.asarray(dt, dtype=float)))
    return list(tables.values())
