"""Bracelet calibration: the side markers' rigid transforms to the central one (paper Eq. 2).

From N static poses of a unit in view (the paper used 50) with its three markers
detected, each pose gives the relative transforms ``c_T_l = (w_T_c)⁻¹ w_T_l`` and
``c_T_r``.  Their rotations are averaged on SO(3) (the chordal L2 mean, the rotation
nearest to the mean matrix) and their translations by least squares.  To weigh
rotation and translation consistently, the final fit is the Söderkvist & Wedin
(1993) least-squares rigid transform between the side marker's four corners in its
own frame and the same corners expressed in the central frame, over all poses.

A pose whose relative rotation sits far from the consensus (an ArUco flip, or a
marker knocked loose) is flagged and left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.conventions import MARKER_SIZE_M


def rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform ``T`` with ``target ≈ T · source`` (Söderkvist & Wedin 1993).

    ``source`` and ``target`` are (K, 3) point sets in correspondence.
    """
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    H = (source - cs).T @ (target - ct)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = ct - R @ cs
    return T


def marker_corners(size: float) -> np.ndarray:
    """The four corners of a square marker in its own frame (ArUco order), (4, 3)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass
class BraceletCalibration:
    """Estimate ``unit_T_left`` and ``unit_T_right`` from static poses.

    Parameters
    ----------
    marker_size : float
        Printed marker side (m), for the corner-based fit.
    outlier_deg : float
        A pose whose relative rotation is farther than this from the consensus is flagged.
    min_poses : int
        Refuse fewer usable poses.

    Attributes
    ----------
    unit_T_left_, unit_T_right_ : (4, 4) arrays
    flagged_ : dict
        Indices of the poses left out, per side.
    report_ : dict
        Spread (RMS distance of each pose's estimate from the fit, mm and deg) per side.
    """

    marker_size: float = MARKER_SIZE_M
    outlier_deg: float = 5.0
    min_poses: int = 10

    def estimate(self, w_T_central: np.ndarray, w_T_left: np.ndarray, w_T_right: np.ndarray) -> BraceletCalibration:
        w_T_central = np.asarray(w_T_central, dtype=float)
        if w_T_central.ndim != 3 or w_T_central.shape[1:] != (4, 4):
            raise CalibrationError(f"poses must be (N, 4, 4) arrays, got {w_T_central.shape}")
        self.flagged_ = {}
        self.report_ = {"poses": int(w_T_central.shape[0])}
        fits = {}
        for side, w_T_side in (
            ("left", np.asarray(w_T_left, dtype=float)),
            ("right", np.asarray(w_T_right, dtype=float)),
        ):
            if w_T_side.shape != w_T_central.shape:
                raise CalibrationError(f"{side} poses have shape {w_T_side.shape}; expected {w_T_central.shape}")
            fits[side] = self._fit_side(side, w_T_central, w_T_side)
        self.unit_T_left_, self.unit_T_right_ = fits["left"], fits["right"]
        return self

    def _fit_side(self, side: str, w_T_c: np.ndarray, w_T_s: np.ndarray) -> np.ndarray:
        c_T_s = np.linalg.inv(w_T_c) @ w_T_s
        rotations = Rotation.from_matrix(c_T_s[:, :3, :3])
        # Consensus by a robust start (the medoid), then the chordal mean of the inliers.
        dist = np.array([np.linalg.norm((rotations[i].inv() * rotations).magnitude()) for i in range(len(rotations))])
        medoid = rotations[int(np.argmin(dist))]
        angle = np.rad2deg((medoid.inv() * rotations).magnitude())
        inliers = angle < self.outlier_deg
        self.flagged_[side] = np.flatnonzero(~inliers).tolist()
        if inliers.sum() < self.min_poses:
            raise CalibrationError(
                f"only {int(inliers.sum())} consistent {side}-marker poses out of {len(angle)}; "
                f"record at least {self.min_poses} static poses with all three markers detected"
            )
        corners = marker_corners(self.marker_size)
        source = np.concatenate([corners] * int(inliers.sum()))
        target = np.concatenate([(T[:3, :3] @ corners.T).T + T[:3, 3] for T in c_T_s[inliers]])
        fit = rigid_fit(source, target)
        # Per-pose spread around the fit.
        rel = np.linalg.inv(fit) @ c_T_s[inliers]
        pos_mm = 1000.0 * np.linalg.norm(rel[:, :3, 3], axis=1)
        rot_deg = np.rad2deg(Rotation.from_matrix(rel[:, :3, :3]).magnitude())
        self.report_[side] = {
            "used_poses": int(inliers.sum()),
            "flagged_poses": self.flagged_[side],
            "spread_position_rms_mm": float(np.sqrt(np.mean(pos_mm**2))),
            "spread_rotation_rms_deg": float(np.sqrt(np.mean(rot_deg**2))),
            "standard_error_position_mm": float(np.sqrt(np.mean(pos_mm**2)) / np.sqrt(inliers.sum())),
            "standard_error_rotation_deg": float(np.sqrt(np.mean(rot_deg**2)) / np.sqrt(inliers.sum())),
        }
        return fit
