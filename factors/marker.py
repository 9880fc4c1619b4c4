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


def _skew_vector(M: np.ndarray) -> np.ndarray:
    """``(M − Mᵀ)^∨ / 2`` of (N, 3, 3) matrices: (N, 3)."""
    return 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)


def rotation_logmap(R: np.ndarray) -> np.ndarray:
    """``Rot3.Logmap`` of (N, 3, 3) rotation matrices, vectorised: (N, 3) rotation vectors."""
    R = np.asarray(R, dtype=float)
    cos = np.clip(0.5 * (np.einsum("nii->n", R) - 1.0), -1.0, 1.0)
    theta = np.arccos(cos)
    axis_sin = _skew_vector(R)  # sin(θ) · axis
    sin = np.sin(theta)
    out = np.empty((R.shape[0], 3))
    small = theta < 1e-4
    # θ → 0: ω ≈ (1 + θ²/6) · sin(θ) axis.
    out[small] = axis_sin[small] * (1.0 + theta[small, None] ** 2 / 6.0)
    near_pi = theta > np.pi - 1e-3
    regular = ~(small | near_pi)
    out[regular] = axis_sin[regular] * (theta[regular] / sin[regular])[:, None]
    if np.any(near_pi):
        # sin θ ≈ 0 leaves the axis to the symmetric part, R + Rᵀ = 2cos θ I + 2(1 − cos θ) nnᵀ:
        # n from the largest diagonal entry of nnᵀ, its sign from the antisymmetric part.
        Rp = R[near_pi]
        c = cos[near_pi, None, None]
        nn = (0.5 * (Rp + np.swapaxes(Rp, 1, 2)) - c * np.eye(3)) / (1.0 - c)
        j = np.argmax(np.einsum("nii->ni", nn), axis=1)
        col = nn[np.arange(Rp.shape[0]), :, j]
        axis = col / np.sqrt(np.maximum(nn[np.arange(Rp.shape[0]), j, j], 1e-300))[:, None]
        sign = np.where(np.einsum("ni,ni->n", axis, axis_sin[near_pi]) < 0.0, -1.0, 1.0)
        out[near_pi] = sign[:, None] * axis * theta[near_pi, None]
    return out


def pose_logmap(T: np.ndarray) -> np.ndarray:
    """``Pose3.Logmap`` of (N, 4, 4) poses, vectorised: (N, 6) in GTSAM's [ω; v] order.

    ``v = V(ω)⁻¹ t`` with the closed form of Agrawal (IROS 2006, Eq. 14), as GTSAM.
    """
    T = np.asarray(T, dtype=float)
    w = rotation_logmap(T[:, :3, :3])
    t = T[:, :3, 3]
    theta = np.linalg.norm(w, axis=1)
    u = t.copy()
    big = theta >= 1e-10
    if np.any(big):
        th = theta[big, None]
        axis = w[big] / th
        Wt = np.cross(axis, t[big])
        WWt = np.cross(axis, Wt)
        u[big] = t[big] - 0.5 * th * Wt + (1.0 - th / (2.0 * np.tan(0.5 * th))) * WWt
    return np.concatenate([w, u], axis=1)


def choose_ippe_solutions(
    main: np.ndarray,
    alternative: np.ndarray,
    predicted: np.ndarray,
    information: np.ndarray,
    *,
    gate: float = 22.5,
    margin: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`choose_ippe_solution` for N observations at once.

    ``main``, ``alternative`` and ``predicted`` are (N, 4, 4) (NaN alternative or
    prediction: keep the main solution); ``information`` is (N, 6, 6), the inverse of
    the covariance the scalar function takes.  Returns ``(w_T_marker (N, 4, 4),
    flipped (N,))``.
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

        def distance(Z: np.ndarray) -> np.ndarray:
            # Log(z⁻¹ · P): the relative pose in z's frame.
            Rz_t = np.swapaxes(Z[:, :3, :3], 1, 2)
            E = np.zeros_like(P)
            E[:, :3, :3] = Rz_t @ P[:, :3, :3]
            E[:, :3, 3] = np.einsum("nij,nj->ni", Rz_t, P[:, :3, 3] - Z[:, :3, 3])
            E[:, 3, 3] = 1.0
            e = pose_logmap(E)
            return np.einsum("ni,nij,nj->n", e, info, e)

        d_main = distance(main[usable])
        d_alt = distance(alternative[usable])
        flipped[usable] = (d_main > gate) & (margin * d_alt < d_main)
    return np.where(flipped[:, None, None], alternative, main), flipped


def pose_adjoints(T: np.ndarray) -> np.ndarray:
    """``Ad(T)`` (N, 6, 6) of (N, 4, 4) poses in GTSAM's [ω; v] order: ``[[R, 0], [[t]× R, R]]``."""
    T = np.asarray(T, dtype=float)
    R, t = T[:, :3, :3], T[:, :3, 3]
    skew = np.zeros((T.shape[0], 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    Ad = np.zeros((T.shape[0], 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = skew @ R
    return Ad


def imu_pose_prior_factor(
    unit: str, k: int, w_T_imu: np.ndarray, covariance: np.ndarray, kernel: str = "huber", threshold: float = 1.345
) -> gtsam.PriorFactorPose3:
    """:func:`marker_prior_factor` with its measurement and noise already moved onto the IMU frame.

    ``w_T_imu = z · imu_T_m⁻¹`` (4×4) and ``covariance = Ad(imu_T_m) Σ Ad(imu_T_m)ᵀ``, as
    the batch builder computes them for a whole window at once.
    """
    return gtsam.PriorFactorPose3(keys.X(unit, k), gtsam.Pose3(w_T_imu), robust_noise(covariance, kernel, threshold))
