"""A unit's pose from its markers, frame by frame; stillness; robust mean poses.

Every marker row gives the unit's (central marker's) pose through the bracelet transform,
``w_T_unit = w_T_marker · (unit_T_marker)⁻¹``.  The rows of one (camera, frame) are
averaged when they agree; an ArUco flip (a marker pose mirrored about the viewing ray)
disagrees by tens of degrees and is left out.  Static steps of the calibration need the
unit still: :func:`still_frames` keeps the frames in which it barely moves, and the steps
refuse a recording in which it does not (a walking trial given as static poses).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.calibration import CalibrationError
from gaitsam.calibration.static import detect_static_intervals
from gaitsam.session import ImuStream, MarkerObservations
from gaitsam.subject import UnitPlacement

OUTLIER_DEG = 5.0
"""A pose farther than this from its group's consensus is an outlier (an ArUco flip)."""
STILL_SPEED_M_S = 0.06
"""A unit moving slower than this (and turning slower than :data:`STILL_RATE_RAD_S`) is still,
measured between the mean poses of :data:`STILL_BLOCK_S` blocks (marker noise alone gives
about 2 cm/s and 2 °/s there; a hand moving the unit between poses 30 cm/s)."""
STILL_RATE_RAD_S = 0.17
STILL_BLOCK_S = 0.2


@dataclass
class UnitPoseSeries:
    """One unit's pose per (camera, frame), in time order per camera.

    Attributes
    ----------
    camera : (N,) str array
    frame : (N,) int array
    t : (N,) array
        Camera-clock time (s).
    poses : (N, 4, 4) array
        ``w_T_unit``.
    roles : (N,) int array
        How many markers agreed on each pose.
    """

    camera: np.ndarray
    frame: np.ndarray
    t: np.ndarray
    poses: np.ndarray
    roles: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)

    def select(self, index: np.ndarray) -> UnitPoseSeries:
        return UnitPoseSeries(
            self.camera[index], self.frame[index], self.t[index], self.poses[index], self.roles[index]
        )


def mean_pose(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean of poses (N, 4, 4): the medoid's inliers (within :data:`OUTLIER_DEG`),
    rotations by the chordal L2 mean, positions by the mean.  Returns the pose and the
    inlier mask."""
    poses = np.asarray(poses, dtype=float)
    R = Rotation.from_matrix(poses[:, :3, :3])
    if len(poses) > 200:  # the medoid of a subsample is as good a consensus
        sub = R[np.linspace(0, len(poses) - 1, 200).astype(int)]
    else:
        sub = R
    cost = [np.sum((sub[i].inv() * sub).magnitude()) for i in range(len(sub))]
    medoid = sub[int(np.argmin(cost))]
    inliers = np.rad2deg((medoid.inv() * R).magnitude()) < OUTLIER_DEG
    T = np.eye(4)
    T[:3, :3] = R[inliers].mean().as_matrix()
    T[:3, 3] = poses[inliers, :3, 3].mean(axis=0)
    return T, inliers


def unit_pose_series(markers: MarkerObservations, unit: str, placement: UnitPlacement) -> UnitPoseSeries:
    """The unit's pose in every (camera, frame) that saw one of its markers.

    The roles of one frame are averaged when they agree within :data:`OUTLIER_DEG`; when
    they do not, the central marker's pose is kept (the side markers' flips are the
    commoner, being seen more obliquely), or the frame is dropped without a central one.
    """
    obs = markers.for_unit(unit)
    if not len(obs):
        return UnitPoseSeries(np.zeros(0, str), np.zeros(0, int), np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, int))
    W = obs.poses()
    inv = {role: np.linalg.inv(placement.unit_T_marker(role)) for role in ("central", "left", "right")}
    W_unit = np.array([T @ inv[str(r)] for T, r in zip(W, obs.role)])
    key = np.char.add(np.char.add(obs.camera.astype(str), "#"), obs.frame.astype(str))
    _, first, group = np.unique(key, return_index=True, return_inverse=True)
    cams, frames, times, poses, counts = [], [], [], [], []
    for g in range(first.size):
        rows = np.flatnonzero(group == g)
        if rows.size == 1:
            pose, n = W_unit[rows[0]], 1
        else:
            R = Rotation.from_matrix(W_unit[rows, :3, :3])
            spread = np.rad2deg((R[0].inv() * R).magnitude()).max()
            if spread < OUTLIER_DEG:
                pose = np.eye(4)
                pose[:3, :3] = R.mean().as_matrix()
                pose[:3, 3] = W_unit[rows, :3, 3].mean(axis=0)
                n = rows.size
            else:
                central = rows[obs.role[rows] == "central"]
                if not central.size:
                    continue
                pose, n = W_unit[central[0]], 1
        cams.append(str(obs.camera[rows[0]]))
        frames.append(int(obs.frame[rows[0]]))
        times.append(float(obs.t[rows[0]]))
        poses.append(pose)
        counts.append(n)
    order = np.lexsort((np.asarray(times), np.asarray(cams)))
    return UnitPoseSeries(
        np.asarray(cams)[order],
        np.asarray(frames)[order],
        np.asarray(times)[order],
        np.asarray(poses)[order],
        np.asarray(counts)[order],
    )


def _block_motion(series: UnitPoseSeries, idx: np.ndarray, block_s: float):
    """One camera's poses ``idx`` cut into ``block_s`` blocks: each pose's block, and the
    speed and turning rate between consecutive blocks' mean poses (``None`` below 2 blocks)."""
    t = series.t[idx]
    block = np.floor((t - t[0]) / block_s).astype(int)
    labels, which = np.unique(block, return_inverse=True)
    if labels.size < 2:
        return which, None, None
    members = [idx[which == b] for b in range(labels.size)]
    centre = np.array([series.poses[m, :3, 3].mean(axis=0) for m in members])
    rot = Rotation.concatenate([Rotation.from_matrix(series.poses[m, :3, :3]).mean() for m in members])
    tb = np.array([series.t[m].mean() for m in members])
    dt = np.diff(tb)
    return which, np.linalg.norm(np.diff(centre, axis=0), axis=1) / dt, (rot[:-1].inv() * rot[1:]).magnitude() / dt


def frame_speeds(series: UnitPoseSeries, block_s: float = STILL_BLOCK_S) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and turning rate (rad/s) of the unit at each pose.

    A marker pose is noisy (a centimetre in depth at 2 m), so the speed between consecutive
    frames would be noise; each camera's frames are cut into blocks of ``block_s``, the
    blocks' mean poses compared with their neighbours', and each pose gets the slower of
    its block's two comparisons (NaN where a camera saw fewer than two blocks).
    """
    speed = np.full(len(series), np.nan)
    rate = np.full(len(series), np.nan)
    for cam in np.unique(series.camera):
        idx = np.flatnonzero(series.camera == cam)
        which, v, w = _block_motion(series, idx, block_s)
        if v is None:
            continue
        speed[idx] = np.fmin(np.r_[v, np.nan], np.r_[np.nan, v])[which]
        rate[idx] = np.fmin(np.r_[w, np.nan], np.r_[np.nan, w])[which]
    return speed, rate


def still_frames(
    series: UnitPoseSeries,
    *,
    max_speed: float = STILL_SPEED_M_S,
    max_rate: float = STILL_RATE_RAD_S,
    min_still_s: float = 0.4,
    block_s: float = STILL_BLOCK_S,
) -> np.ndarray:
    """Mask of the poses at which the unit is still, in runs of at least ``min_still_s``
    per camera.  A block is still when it is slow against one of its neighbours
    (:func:`frame_speeds`); a run of still blocks ends wherever the unit moved between two
    consecutive blocks."""
    out = np.zeros(len(series), dtype=bool)
    for cam in np.unique(series.camera):
        idx = np.flatnonzero(series.camera == cam)
        which, v, w = _block_motion(series, idx, block_s)
        if v is None:
            continue
        slow = (v < max_speed) & (w < max_rate)  # between block b and b + 1
        still = np.r_[False, slow] | np.r_[slow, False]
        b = 0
        while b < still.size:
            if not still[b]:
                b += 1
                continue
            e = b
            while e + 1 < still.size and still[e + 1] and slow[e]:
                e += 1
            frames = idx[(which >= b) & (which <= e)]
            if series.t[frames[-1]] - series.t[frames[0]] >= min_still_s - block_s:
                out[frames] = True
            b = e + 1
    return out


def still_runs(series: UnitPoseSeries, *, block_s: float = STILL_BLOCK_S, **kwargs) -> tuple[np.ndarray, int]:
    """The still mask (:func:`still_frames`) and the number of separate still periods (in
    the camera that saw the most)."""
    still = still_frames(series, block_s=block_s, **kwargs)
    best = 0
    for cam in np.unique(series.camera):
        idx = np.flatnonzero(series.camera == cam)
        which, v, w = _block_motion(series, idx, block_s)
        if v is None:
            continue
        block_still = np.array([still[idx[which == b]].all() for b in range(v.size + 1)])
        slow = (v < STILL_SPEED_M_S) & (w < STILL_RATE_RAD_S)
        starts = block_still & ~np.r_[False, block_still[:-1] & slow]
        best = max(best, int(starts.sum()))
    return still, best


def require_still(
    series: UnitPoseSeries,
    unit: str,
    what: str,
    *,
    min_fraction: float | None = None,
    min_runs: int | None = None,
    block_s: float = STILL_BLOCK_S,
) -> np.ndarray:
    """The still mask, or a :class:`CalibrationError` when the unit was still too little:
    in less than ``min_fraction`` of the frames (a static posture) or in fewer than
    ``min_runs`` separate periods (static poses with moves between them)."""
    if len(series) < 10:
        raise CalibrationError(
            f"unit {unit} is seen in only {len(series)} camera frames of the {what}; it must stay in view"
        )
    speed, rate = frame_speeds(series, block_s)
    if np.isnan(speed).all():
        span = float(np.ptp(series.t))
        raise CalibrationError(
            f"the {what} is too short ({span:.1f} s of unit {unit} in view) to tell whether the unit is still; "
            f"record at least {max(1.0, 4 * block_s):.0f} s"
        )
    still, runs = still_runs(series, block_s=block_s, min_still_s=max(0.4, 2 * block_s))
    if (min_fraction is not None and still.mean() < min_fraction) or (min_runs is not None and runs < min_runs):
        need = (
            f"still in at least {100 * min_fraction:.0f} % of it"
            if min_fraction is not None
            else f"{min_runs} still poses"
        )
        raise CalibrationError(
            f"unit {unit} was still in {100 * still.mean():.0f} % of the {what} ({runs} still periods; median speed "
            f"{np.nanmedian(speed):.2f} m/s, turning {np.rad2deg(np.nanmedian(rate)):.0f} deg/s), and it needs to be "
            f"{need}: this is not a static recording (a walking trial?). Record the {what} with the unit held still"
        )
    return still


IMU_STILL_VARIANCE = 0.01
"""(m/s²)² summed over axes: an MPU-6050 lying still shows about 1e-3, a hand holding it a
few times that, walking 10–100."""


def require_imu_still(
    stream: ImuStream, unit: str, what: str, *, min_fraction: float | None = None, min_intervals: int | None = None
) -> None:
    """Refuse a recording whose IMU says the unit was not still: still less than
    ``min_fraction`` of the time, or in fewer than ``min_intervals`` separate periods.

    The accelerometer's variance over 0.25 s windows does not depend on the IMU's clock, and
    it tells a standing subject from a walking one where half-second averages of marker
    poses cannot (a sacrum on a treadmill oscillates about a fixed place).
    """
    if len(stream) < 20:
        return
    intervals = detect_static_intervals(
        stream.t, stream.acc, window_s=0.25, min_variance=IMU_STILL_VARIANCE, min_duration_s=0.3, trim_s=0.05
    )
    still = sum(iv.stop - iv.start for iv in intervals) / len(stream)
    if (min_fraction is not None and still < min_fraction) or (
        min_intervals is not None and len(intervals) < min_intervals
    ):
        need = (
            f"still {100 * min_fraction:.0f} % of the time"
            if min_fraction is not None
            else f"{min_intervals} still poses"
        )
        raise CalibrationError(
            f"unit {unit}'s IMU was still in {100 * still:.0f} % of the {what} ({len(intervals)} still periods), and "
            f"it needs to be {need}: this is not a static recording (a walking trial?). Record the {what} with the "
            "unit held still"
        )
