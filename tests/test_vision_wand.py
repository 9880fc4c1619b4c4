"""Calibration wand: pivot calibration on synthetic wand poses with a known tip."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.conventions import pose_matrix
from gaitsam.vision import Camera, PivotCalibration, VisionError, WandTracker, render_markers, wand_tip_positions
from gaitsam.vision.render import look_at
from gaitsam.vision.video import Frame

TIP = np.array([0.01, -0.30, -0.005])  # 30 cm below the marker centre, in the marker frame
PIVOT = np.array([0.10, 0.02, -0.05])  # the dimple on the floor, in R0
# The wand's marker faces backwards (−X), towards the cameras: Z = −X, Y = up, X = +Z.
FACING_BACKWARDS = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def pivoting_poses(n: int, rng: np.random.Generator, spread_deg: float = 25.0) -> np.ndarray:
    """Wand marker poses rotating about a fixed tip: w_T_wand · tip = PIVOT."""
    poses = []
    for _ in range(n):
        R = Rotation.from_rotvec(np.deg2rad(spread_deg) * rng.uniform(-1, 1, 3)).as_matrix() @ FACING_BACKWARDS
        poses.append(pose_matrix(R, PIVOT - R @ TIP))
    return np.array(poses)


def perturb(poses: np.ndarray, rng: np.random.Generator, position_std: float, angle_std_deg: float) -> np.ndarray:
    out = poses.copy()
    for T in out:
        T[:3, :3] = Rotation.from_rotvec(np.deg2rad(angle_std_deg) * rng.normal(size=3)).as_matrix() @ T[:3, :3]
        T[:3, 3] += rng.normal(0.0, position_std, 3)
    return out


def test_pivot_calibration_recovers_the_known_tip_exactly():
    poses = pivoting_poses(20, np.random.default_rng(0))
    pivot = PivotCalibration().calibrate(poses)
    np.testing.assert_allclose(pivot.tip_, TIP, atol=1e-9)
    np.testing.assert_allclose(pivot.pivot_, PIVOT, atol=1e-9)
    assert pivot.rms_ < 1e-9
    np.testing.assert_allclose(wand_tip_positions(poses, pivot.tip_), np.tile(PIVOT, (20, 1)), atol=1e-9)


def test_pivot_calibration_with_noisy_poses_and_flipped_solutions():
    rng = np.random.default_rng(1)
    truth = pivoting_poses(60, rng)
    good = perturb(truth, rng, position_std=0.001, angle_std_deg=0.3)
    # A flip: the same position, the orientation mirrored (here: tilted 30° about the marker's X).
    flip = Rotation.from_rotvec(np.deg2rad(30.0) * np.array([1.0, 0.0, 0.0])).as_matrix()
    wrong = good.copy()
    wrong[:, :3, :3] = good[:, :3, :3] @ flip
    # In 10 frames the detector ranked the flip first; elsewhere the flip is the alternative.
    flipped = rng.choice(60, 10, replace=False)
    is_flipped = np.isin(np.arange(60), flipped)[:, None, None]
    measured = np.where(is_flipped, wrong, good)
    alt = np.where(is_flipped, good, wrong)
    pivot = PivotCalibration().calibrate(measured, alt)
    assert set(np.flatnonzero(pivot.used_alt_)) == set(flipped)
    assert np.linalg.norm(pivot.tip_ - TIP) < 0.003
    assert np.linalg.norm(pivot.pivot_ - PIVOT) < 0.003
    assert pivot.rms_ < 0.005


def test_pivot_calibration_needs_rotation():
    poses = pivoting_poses(20, np.random.default_rng(2), spread_deg=2.0)
    with pytest.raises(VisionError, match="rotated only"):
        PivotCalibration().calibrate(poses)
    with pytest.raises(VisionError, match="at least 4"):
        PivotCalibration().calibrate(poses[:3])


def test_wand_tracker_gives_the_tip_in_r0_from_rendered_frames():
    """The wand's 8 cm marker rendered while pivoting: pivot calibration on detected poses, then the tip."""
    rng = np.random.default_rng(3)
    camera = Camera.from_fov((1280, 720), 60.0, name="cam1", w_T_camera=look_at([-1.2, 0.5, 0.2], [0.1, 0.25, 0.0]))
    truth = pivoting_poses(16, rng, spread_deg=20.0)
    frames = [
        Frame(k, k / 60.0, render_markers(camera, {42: T}, 0.08, "DICT_4X4_50", noise_std=2.0, rng=rng))
        for k, T in enumerate(truth)
    ]
    tracker = WandTracker(camera, "DICT_4X4_50", 42, 0.08).track(frames)
    assert len(tracker.t_) == 16
    pivot = PivotCalibration().calibrate(tracker.w_T_wand_, tracker.w_T_wand_alt_)
    assert np.linalg.norm(pivot.tip_ - TIP) < 0.005
    assert np.linalg.norm(pivot.pivot_ - PIVOT) < 0.005
    tips = WandTracker(camera, "DICT_4X4_50", 42, 0.08, tip=pivot.tip_).track(frames).tip_positions_
    assert np.max(np.linalg.norm(tips - PIVOT, axis=1)) < 0.01


def test_wand_tracker_needs_extrinsics():
    camera = Camera.from_fov((640, 480), 60.0)
    with pytest.raises(VisionError, match="world-frame"):
        WandTracker(camera, "DICT_4X4_50", 42, 0.08)
