"""Calibration wand: its large marker, pivot calibration of its tip, tip positions in R0.

The wand is a rigid stick with one large ArUco marker and a pointed tip.  Its tip
offset in the marker frame is found by **pivot calibration**: the operator keeps
the tip on a fixed point (a dimple) and rotates the wand about it.  Every pose
``w_T_wand_i = (R_i, t_i)`` of the marker then satisfies ``R_i · tip + t_i = pivot``,
linear in the unknown tip (marker frame) and pivot (R0)::

    [R_i  −I] [tip; pivot] = −t_i

solved by least squares over all frames (the standard algebraic pivot
calibration; Yaniv 2015, "Which pivot calibration?", SPIE 9415).  A face-on marker
may come with the flipped IPPE pose (see :mod:`gaitsam.vision.detect`); when both
solutions are given, each frame keeps the one consistent with the current pivot
estimate and the solve is repeated.

The anatomical calibration (issue "Calibration") then points the tip at landmarks:
:meth:`WandTracker.track` gives the tip position in R0 per frame.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from gaitsam.vision.camera import Camera
from gaitsam.vision.detect import MarkerDetector
from gaitsam.vision.dictionary import VisionError
from gaitsam.vision.video import Frame


def wand_tip_positions(w_T_wand: np.ndarray, tip: np.ndarray) -> np.ndarray:
    """Tip positions ``(N, 3)`` in R0 from wand marker poses ``(N, 4, 4)`` and the tip in the marker frame."""
    T = np.asarray(w_T_wand, dtype=float).reshape(-1, 4, 4)
    return np.einsum("nij,j->ni", T[:, :3, :3], np.asarray(tip, dtype=float)) + T[:, :3, 3]


def _solve_pivot(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = T.shape[0]
    A = np.zeros((3 * n, 6))
    A[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    A[:, 3:] = -np.tile(np.eye(3), (n, 1))
    b = -T[:, :3, 3].reshape(3 * n)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    tip, pivot = x[:3], x[3:]
    residuals = np.linalg.norm(wand_tip_positions(T, tip) - pivot, axis=1)
    return tip, pivot, residuals


class PivotCalibration:
    """Least-squares pivot calibration of a wand tip.

    Parameters
    ----------
    min_rotation_deg : float
        The wand's orientations must spread at least this much (largest angle between
        any pose and the mean), or the tip is not observable.

    Attributes
    ----------
    tip_ : (3,) array
        Tip in the wand marker frame (m).
    pivot_ : (3,) array
        The fixed pivot point in R0 (m).
    residuals_ : (N,) array
        Per-frame distance between the predicted tip and the pivot (m).
    rms_ : float
    used_alt_ : (N,) bool array
        Frames where the alternative IPPE pose was the consistent one.
    """

    def __init__(self, min_rotation_deg: float = 15.0) -> None:
        self.min_rotation_deg = min_rotation_deg

    def calibrate(self, w_T_wand: np.ndarray, w_T_wand_alt: np.ndarray | None = None) -> PivotCalibration:
        """Estimate the tip from poses ``(N, 4, 4)`` (and optionally their flipped alternatives)."""
        T = np.asarray(w_T_wand, dtype=float).reshape(-1, 4, 4)
        if T.shape[0] < 4:
            raise VisionError(f"pivot calibration needs at least 4 wand poses, got {T.shape[0]}")
        spread = self._rotation_spread_deg(T[:, :3, :3])
        if spread < self.min_rotation_deg:
            raise VisionError(
                f"pivot calibration: the wand rotated only {spread:.1f}° about its tip (need ≥ "
                f"{self.min_rotation_deg:.0f}°); tilt it further in several directions while keeping the tip still"
            )
        chosen = T.copy()
        used_alt = np.zeros(T.shape[0], dtype=bool)
        tip, pivot, residuals = _solve_pivot(chosen)
        if w_T_wand_alt is not None:
            alt = np.asarray(w_T_wand_alt, dtype=float).reshape(T.shape)
            # A robust start: flipped frames are outliers of the first solve, so re-solve on the
            # better-fitting 70 % a few times before letting each frame pick its solution.
            keep = np.ones(T.shape[0], dtype=bool)
            for _ in range(3):
                tip, pivot, _ = _solve_pivot(T[keep])
                r = np.linalg.norm(wand_tip_positions(T, tip) - pivot, axis=1)
                keep = r <= np.quantile(r, 0.7)
            for _ in range(10):
                r_best = np.linalg.norm(wand_tip_positions(T, tip) - pivot, axis=1)
                r_alt = np.linalg.norm(wand_tip_positions(alt, tip) - pivot, axis=1)
                new_used = r_alt < r_best
                chosen = np.where(new_used[:, None, None], alt, T)
                tip, pivot, residuals = _solve_pivot(chosen)
                if np.array_equal(new_used, used_alt):
                    break
                used_alt = new_used
        self.tip_ = tip
        self.pivot_ = pivot
        self.residuals_ = residuals
        self.rms_ = float(np.sqrt(np.mean(residuals**2)))
        self.used_alt_ = used_alt
        return self

    @staticmethod
    def _rotation_spread_deg(R: np.ndarray) -> float:
        from scipy.spatial.transform import Rotation

        rotations = Rotation.from_matrix(R)
        mean = rotations.mean()
        return float(np.degrees(np.max((mean.inv() * rotations).magnitude())))


class WandTracker:
    """Detect the wand's marker in one camera's frames and give its tip in R0.

    Parameters
    ----------
    camera : Camera
        With ``w_T_camera``.
    dictionary : str
    marker_id : int
    marker_size : float
        Printed side of the wand's large marker (m).
    tip : (3,) array, optional
        Tip in the marker frame (from :class:`PivotCalibration`); without it only poses are tracked.

    Attributes
    ----------
    t_ : (N,) array
    frame_ : (N,) int array
    w_T_wand_, w_T_wand_alt_ : (N, 4, 4) arrays
        Both IPPE poses of the wand marker, in frames where it was detected.
    tip_positions_ : (N, 3) array or None
    """

    def __init__(
        self, camera: Camera, dictionary: str, marker_id: int, marker_size: float, tip: np.ndarray | None = None
    ) -> None:
        self.camera = camera
        self.camera.require_extrinsics()
        self.detector = MarkerDetector(camera, dictionary, marker_size, ids={int(marker_id)})
        self.tip = None if tip is None else np.asarray(tip, dtype=float).reshape(3)

    def track(self, frames: Iterable[Frame]) -> WandTracker:
        w_T_camera = self.camera.w_T_camera
        t, index, poses, alts = [], [], [], []
        for frame in frames:
            self.detector.detect(frame.image)
            for d in self.detector.detections_:
                t.append(frame.t)
                index.append(frame.index)
                poses.append(w_T_camera @ d.c_T_marker)
                alts.append(w_T_camera @ d.c_T_marker_alt)
        self.t_ = np.asarray(t)
        self.frame_ = np.asarray(index, dtype=int)
        self.w_T_wand_ = np.asarray(poses).reshape(-1, 4, 4)
        self.w_T_wand_alt_ = np.asarray(alts).reshape(-1, 4, 4)
        self.tip_positions_ = None if self.tip is None else wand_tip_positions(self.w_T_wand_, self.tip)
        return self
