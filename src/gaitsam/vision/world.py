"""World frame R0 from a floor marker, and each camera's pose in it with its uncertainty.

R0 is X forward (walking direction), Y up, Z right (gaitsam.conventions).  A large
ArUco marker lying flat on the floor (or treadmill deck) defines it:

* the marker lies **face up**, so its Z axis is R0's Y (up);
* its printed X axis (left to right along its top edge) points **forward**, along
  the walking direction, so marker X = R0 X;
* hence its printed Y axis ("up" on the printed page) points to the walker's
  **left**: marker Y = −Z of R0;
* its centre is R0's origin, unless ``w_T_floor`` places it elsewhere (e.g. the
  marker lies 1 m behind the treadmill's centre).

That is ``w_R_floor`` = :data:`R0_R_FLOOR_MARKER` (columns: the marker's axes in R0).

Each camera is static, so all its views of the floor marker are stacked into one
Perspective-n-Point problem (initialised by the best IPPE solution,
Collins & Bartoli 2014, refined by Levenberg–Marquardt on every corner of every
view).  The pose covariance is the Gauss–Newton one, σ² (JᵀJ)⁻¹, with σ the larger
of the residual RMS and ``pixel_sigma``, propagated to ``w_T_camera`` as a right
perturbation ξ = [ω; v] (GTSAM's Pose3 tangent order).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.conventions import pose_matrix
from gaitsam.vision.camera import Camera
from gaitsam.vision.detect import MarkerDetector, marker_object_points
from gaitsam.vision.dictionary import VisionError

R0_R_FLOOR_MARKER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Floor-marker axes in R0 (columns): x_m = +X (forward), y_m = −Z (left), z_m = +Y (up)."""

W_T_FLOOR_DEFAULT = pose_matrix(R0_R_FLOOR_MARKER, np.zeros(3))


def _pose_from_rt(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return pose_matrix(cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0], np.asarray(tvec).reshape(3))


class WorldFrameEstimator:
    """Estimate a camera's pose in R0 from views of the floor marker.

    Parameters
    ----------
    floor_marker_id : int
    floor_marker_size : float
        Printed side of the floor marker (m).
    dictionary : str
    w_T_floor : (4, 4) array, optional
        Floor-marker pose in R0; default :data:`W_T_FLOOR_DEFAULT`.
    pixel_sigma : float
        Lower bound on the corner noise (px) used for the covariance.

    Attributes
    ----------
    camera_ : Camera
        The input camera with ``w_T_camera`` and ``w_T_camera_cov`` set.
    c_T_floor_ : (4, 4) array
    rms_ : float
        RMS corner reprojection error over all views (px).
    views_used_ : int
    position_std_ : (3,) array
        Standard deviation of the camera position in R0 (m).
    rotation_std_deg_ : (3,) array
        Standard deviation of the camera orientation (deg, about the camera's axes).
    """

    def __init__(
        self,
        floor_marker_id: int,
        floor_marker_size: float,
        dictionary: str,
        *,
        w_T_floor: np.ndarray | None = None,
        pixel_sigma: float = 0.3,
    ) -> None:
        self.floor_marker_id = int(floor_marker_id)
        self.floor_marker_size = float(floor_marker_size)
        self.dictionary = dictionary
        self.w_T_floor = W_T_FLOOR_DEFAULT.copy() if w_T_floor is None else np.asarray(w_T_floor, dtype=float)
        self.pixel_sigma = float(pixel_sigma)

    def estimate(self, camera: Camera, images: Iterable[np.ndarray]) -> WorldFrameEstimator:
        """Detect the floor marker in ``images`` (one static camera) and estimate ``w_T_camera``."""
        detector = MarkerDetector(
            camera, self.dictionary, self.floor_marker_size, ids={self.floor_marker_id}, corner_refinement="edges"
        )
        views = []
        n_images = 0
        for image in images:
            n_images += 1
            detector.detect(image)
            views.extend(detector.detections_)
        if not views:
            raise VisionError(
                f"camera {camera.name!r}: floor marker id {self.floor_marker_id} not found in any of its "
                f"{n_images} image(s); check the dictionary ({self.dictionary}), the id and that the marker is in view"
            )
        image_points = np.concatenate([v.corners for v in views]).astype(np.float64)
        object_points = np.tile(marker_object_points(self.floor_marker_size), (len(views), 1))
        best = min(views, key=lambda v: v.reproj_error)
        candidates = []
        for c_T in (best.c_T_marker, best.c_T_marker_alt):
            rvec = cv2.Rodrigues(c_T[:3, :3])[0]
            tvec = c_T[:3, 3].reshape(3, 1).copy()
            rvec, tvec = cv2.solvePnPRefineLM(
                object_points, image_points, camera.camera_matrix, camera.dist_coeffs, rvec, tvec
            )
            projected, jacobian = cv2.projectPoints(object_points, rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
            residual = projected.reshape(-1, 2) - image_points
            candidates.append((float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))), rvec, tvec, jacobian, residual))
        rms, rvec, tvec, jacobian, residual = min(candidates, key=lambda c: c[0])
        c_T_floor = _pose_from_rt(rvec, tvec)
        w_T_camera = self.w_T_floor @ np.linalg.inv(c_T_floor)

        J = jacobian[:, :6]  # d(pixels)/d(rvec, tvec)
        dof = max(residual.size - 6, 1)
        sigma2 = max(float(np.sum(residual**2)) / dof, self.pixel_sigma**2)
        cov_rt = sigma2 * np.linalg.pinv(J.T @ J)
        # Propagate (rvec, tvec) → right perturbation of w_T_camera by central differences.
        G = np.zeros((6, 6))
        h = 1e-6
        inv0 = np.linalg.inv(w_T_camera)
        for k in range(6):
            dx = np.zeros(6)
            dx[k] = h
            poses = []
            for sign in (1.0, -1.0):
                T = self.w_T_floor @ np.linalg.inv(
                    _pose_from_rt(rvec.ravel() + sign * dx[:3], tvec.ravel() + sign * dx[3:])
                )
                D = inv0 @ T
                poses.append(np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]))
            G[:, k] = (poses[0] - poses[1]) / (2 * h)
        cov = G @ cov_rt @ G.T
        cov = 0.5 * (cov + cov.T)

        self.c_T_floor_ = c_T_floor
        self.rms_ = rms
        self.views_used_ = len(views)
        self.camera_ = replace(camera, w_T_camera=w_T_camera, w_T_camera_cov=cov)
        # Position covariance in R0: rotate the body-frame translation block.
        R = w_T_camera[:3, :3]
        self.position_std_ = np.sqrt(np.clip(np.diag(R @ cov[3:, 3:] @ R.T), 0.0, None))
        self.rotation_std_deg_ = np.degrees(np.sqrt(np.clip(np.diag(cov[:3, :3]), 0.0, None)))
        return self
