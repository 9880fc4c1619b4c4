"""Marker pose factors: one ArUco marker, seen by one camera in one frame.

The observation ``z = w_T_m`` (marker ``m`` of unit ``u``) is explained by the unit's
IMU-frame pose ``X = w_T_imu`` through the bracelet geometry
``imu_T_m = (v_T_imu)⁻¹ · v_T_m`` (paper Fig. 3, Eq. 2).  The error lives on SE(3):

    e = Log( z⁻¹ · X · imu_T_m )          (GTSAM [ω; v] order, in the marker frame)

Two forms:

- **Fixed bracelet** (default): ``imu_T_m`` is a constant, so the factor is GTSAM's
  built-in ``PriorFactorPose3`` on ``X`` with measurement ``z · imu_T_m⁻¹``.  A noise
  ``z = T_m · Exp(n)``, ``n ~ N(0, Σ)`` in the marker frame, becomes
  ``X · Exp(Ad(imu_T_m) n)``, so its covariance is ``Ad Σ Adᵀ``.
- **Bracelet as variables** (the paper's c2 with calibration uncertainty): ``v_T_m`` is
  a Pose3 variable ``M(u, role)`` with a tight prior from VIMU calibration, and the
  factor is a ``CustomFactor`` on ``(X, M)``:
  ``∂e/∂X = Jr⁻¹(e) · Ad((imu_T_v · v_T_m)⁻¹)`` and ``∂e/∂M = Jr⁻¹(e)``.

Either way the side markers stand in for an occluded central marker, and a robust
kernel (Huber or Cauchy, :func:`robust_noise`) absorbs outliers and planar-pose
(IPPE) flips.  Quality fields scale the noise (:func:`marker_sigmas`).
"""

from __future__ import annotations

import gtsam
import numpy as np

from . import keys


def robust_noise(covariance: np.ndarray, kernel: str = "huber", threshold: float = 1.345) -> gtsam.noiseModel.Base:
    """A Gaussian noise of ``covariance`` wrapped in a robust M-estimator.

    Parameters
    ----------
    covariance : (n, n) array
    kernel : {"huber", "cauchy", "none"}
        ``none`` keeps the plain Gaussian.
    threshold : float
        The kernel's parameter on the whitened error (Huber 1.345 is 95 % efficient
        on Gaussian data).
    """
    gaussian = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    if kernel == "none":
        return gaussian
    if kernel == "huber":
        m_estimator = gtsam.noiseModel.mEstimator.Huber.Create(threshold)
    elif kernel == "cauchy":
        m_estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(threshold)
    else:
        raise ValueError(f"unknown robust kernel {kernel!r}; choose 'huber', 'cauchy' or 'none'")
    return gtsam.noiseModel.Robust.Create(m_estimator, gaussian)


def marker_sigmas(
    rotation_sigma: float,
    position_sigma: float,
    *,
    reproj_error: float = np.nan,
    reference_reproj_error: float = 0.5,
    w_T_camera: np.ndarray | None = None,
    w_T_marker: np.ndarray | None = None,
    depth_factor: float = 3.0,
) -> np.ndarray:
    """Covariance (6×6, marker frame, [ω; v]) of one marker pose observation.

    The base standard deviations grow with the RMS reprojection error
    (``× max(1, reproj / reference)``); when the camera pose is known, the position
    noise along the camera ray is ``depth_factor`` times the lateral noise (a
    monocular planar pose is weakest in depth), which is rotated into the marker frame.
    """
    scale = 1.0
    if np.isfinite(reproj_error) and reference_reproj_error > 0:
        scale = max(1.0, float(reproj_error) / reference_reproj_error)
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * (scale * rotation_sigma) ** 2
    if w_T_camera is not None and w_T_marker is not None:
        ray = w_T_marker[:3, 3] - w_T_camera[:3, 3]
        ray /= max(np.linalg.norm(ray), 1e-9)
        lateral = (scale * position_sigma) ** 2
        world_cov = lateral * (np.eye(3) + (depth_factor**2 - 1.0) * np.outer(ray, ray))
        R = w_T_marker[:3, :3]
        cov[3:, 3:] = R.T @ world_cov @ R
    else:
        cov[3:, 3:] = np.eye(3) * (scale * position_sigma) ** 2
    return cov


def marker_covariances(
    rotation_sigma: float,
    position_sigma: float,
    reproj_error: np.ndarray,
    w_T_marker: np.ndarray,
    camera_position: np.ndarray | None = None,
    *,
    reference_reproj_error: float = 0.5,
    depth_factor: float = 3.0,
) -> np.ndarray:
    """:func:`marker_sigmas` for N observations at once: ``(N, 6, 6)``.

    ``camera_position`` is ``(N, 3)`` (NaN rows where the camera pose is unknown) or None.
    """
    w_T_marker = np.asarray(w_T_marker, dtype=float)
    n = w_T_marker.shape[0]
    reproj = np.asarray(reproj_error, dtype=float).reshape(n)
    scale = np.ones(n)
    if reference_reproj_error > 0:
        ok = np.isfinite(reproj)
        scale[ok] = np.maximum(1.0, reproj[ok] / reference_reproj_error)
    cov = np.zeros((n, 6, 6))
    cov[:, :3, :3] = np.eye(3) * ((scale * rotation_sigma) ** 2)[:, None, None]
    lateral = (scale * position_sigma) ** 2
    world = np.eye(3)[None] * lateral[:, None, None]
    if camera_position is not None:
        ray = w_T_marker[:, :3, 3] - np.asarray(camera_position, dtype=float)
        norm = np.linalg.norm(ray, axis=1, keepdims=True)
        known = np.all(np.isfinite(ray), axis=1) & (norm[:, 0] > 1e-9)
        ray = np.where(known[:, None], ray / np.where(norm > 1e-9, norm, 1.0), 0.0)
        world = world + (depth_factor**2 - 1.0) * lateral[:, None, None] * np.einsum("ni,nj->nij", ray, ray)
    R = w_T_marker[:, :3, :3]
    cov[:, 3:, 3:] = np.einsum("nji,njk,nkl->nil", R, world, R)
    return cov


def adjoint_covariance(T: gtsam.Pose3, covariance: np.ndarray) -> np.ndarray:
    """``Ad(T) Σ Ad(T)ᵀ``: a right-perturbation covariance moved through ``· T⁻¹``."""
    Ad = T.AdjointMap()
    return Ad @ covariance @ Ad.T


def marker_prior_factor(
    unit: str,
    k: int,
    w_T_marker: gtsam.Pose3,
    imu_T_marker: gtsam.Pose3,
    covariance: np.ndarray,
    kernel: str = "huber",
    threshold: float = 1.345,
) -> gtsam.PriorFactorPose3:
    """A fixed-bracelet marker observation as a built-in ``PriorFactorPose3`` on ``X(unit, k)``.

    ``covariance`` is the observation's 6×6 covariance in the marker frame
    (:func:`marker_sigmas`).
    """
    measured = w_T_marker.compose(imu_T_marker.inverse())
    noise = robust_noise(adjoint_covariance(imu_T_marker, covariance), kernel, threshold)
    return gtsam.PriorFactorPose3(keys.X(unit, k), measured, noise)


def bracelet_marker_error(
    w_T_marker: gtsam.Pose3,
    imu_T_v: gtsam.Pose3,
    w_T_imu: gtsam.Pose3,
    v_T_marker: gtsam.Pose3,
    want_jacobians: bool = False,
) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """``Log(z⁻¹ · X · imu_T_v · v_T_m)`` and its Jacobians w.r.t. ``X`` and ``v_T_m``."""
    imu_T_m = imu_T_v.compose(v_T_marker)
    predicted = w_T_imu.compose(imu_T_m)
    E = w_T_marker.between(predicted)
    if not want_jacobians:
        return gtsam.Pose3.Logmap(E), None
    H_log = np.zeros((6, 6), order="F")
    e = gtsam.Pose3.Logmap(E, H_log)
    # X·Exp(δ)·A = X·A·Exp(Ad(A⁻¹) δ) with A = imu_T_m.
    H_X = H_log @ imu_T_m.inverse().AdjointMap()
    return e, [H_X, H_log]


def bracelet_marker_factor(
    unit: str,
    role: str,
    k: int,
    w_T_marker: gtsam.Pose3,
    v_T_imu: gtsam.Pose3,
    covariance: np.ndarray,
    kernel: str = "huber",
    threshold: float = 1.345,
) -> gtsam.CustomFactor:
    """A marker observation with the bracelet transform ``M(unit, role)`` as a variable."""
    imu_T_v = v_T_imu.inverse()
    factor_keys = [keys.X(unit, k), keys.M(unit, role)]
    noise = robust_noise(covariance, kernel, threshold)

    def error_function(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        e, jac = bracelet_marker_error(
            w_T_marker, imu_T_v, values.atPose3(factor_keys[0]), values.atPose3(factor_keys[1]), H is not None
        )
        if H is not None:
            H[0], H[1] = jac
        return e

    return gtsam.CustomFactor(noise, factor_keys, error_function)


def bracelet_prior_factor(
    unit: str, role: str, v_T_marker: gtsam.Pose3, rotation_sigma: float, position_sigma: float
) -> gtsam.PriorFactorPose3:
    """The VIMU calibration's prior on a bracelet transform (paper Eq. 2, c2 = 1e-3)."""
    sigmas = np.concatenate([np.full(3, rotation_sigma), np.full(3, position_sigma)])
    return gtsam.PriorFactorPose3(keys.M(unit, role), v_T_marker, gtsam.noiseModel.Diagonal.Sigmas(sigmas))


def choose_ippe_solution(
    main: np.ndarray,
    alternative: np.ndarray | None,
    predicted: np.ndarray,
    covariance: np.ndarray,
    *,
    gate: float = 22.5,
    margin: float = 4.0,
) -> tuple[np.ndarray, bool]:
    """Pick the planar-pose solution (main or IPPE alternative) that fits a prediction.

    Distances are squared Mahalanobis norms of ``Log(z⁻¹ · predicted)`` under
    ``covariance``.  The alternative replaces the main solution only when the main
    one is implausible (beyond ``gate``, χ²₆ at 99.9 %) and the alternative is
    ``margin`` times closer: a poor prediction must not flip good observations.
    Returns ``(w_T_marker, flipped)``.
    """
    if alternative is None or not np.all(np.isfinite(alternative)):
        return main, False
    info = np.linalg.inv(covariance)
    P = gtsam.Pose3(predicted)

    def distance(z: np.ndarray) -> float:
        e = gtsam.Pose3.Logmap(gtsam.Pose3(z).between(P))
        return float(e @ info @ e)

    d_main = distance(main)
    if d_main > gate and margin * distance(alternative) < d_main:
        return alternative, True
    return main, False
