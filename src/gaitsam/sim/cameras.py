"""Cameras and marker observations: what a real ArUco pipeline would report.

Each camera (default: two 1080p USB cameras at 60 Hz behind the treadmill, as in
the paper) captures frames at its own times.  For each frame and marker:

1. the marker is *seen* only if it faces the camera: the angle between its normal
   (marker +Z) and the ray to the camera is below ``max_view_angle_deg`` (beyond it
   ArUco fails to decode the bits; this is what loses the heel markers just after
   toe-off, when the plantar-flexed heel faces the floor behind it, paper Sec. IV),
   all four corners are inside the image and its side spans ``min_side_px`` pixels;
   a seen marker is still missed at random with ``miss_probability``;
2. its four corners are projected and disturbed by Gaussian pixel noise whose
   standard deviation grows with obliquity, ``σ = σ_0 (1 + k (1/cos θ − 1))``
   (foreshortened edges localise worse), and with motion blur: a marker whose corners
   travel ``b`` pixels during the exposure has ``σ (1 + g_b b)`` and is lost beyond
   ``max_blur_px`` (the swinging heel moves ~3000 px/s in a 1080p image at 2 m);
3. the pose comes from ``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)`` on those
   corners, which gives both planar solutions (Collins & Bartoli 2014): the best is
   reported and the other is the ``alt_*`` pose.  Depth noise then grows with the
   squared distance and orientation noise with the viewing geometry, as in real
   ArUco data, and the flip happens by itself when noise makes the mirrored pose fit
   better.  A pipeline that tracks markers resolves most of these (it keeps the solution
   nearer the previous frame's pose): ``flip_resolved_probability`` is the share of
   natural flips so resolved; ``flip_probability`` adds flips on top (main and alt
   swapped);
4. with ``limb_radius > 0`` a marker is hidden when the other leg (thigh or shank, as
   a cylinder of that radius between its joint centres) crosses its line of sight:
   from behind the treadmill, the trailing leg hides the leading heel around heel
   strike from one camera but not the other;
5. the pose is expressed in R0 through the *calibrated* camera extrinsics, which
   differ from the truth by ``extrinsic_position_std`` / ``extrinsic_rotation_std_deg``.

Frame timestamps are on the camera clock: true capture time (scaled by the clock
drift) + clock offset + Gaussian jitter; frames are dropped at random with
``drop_probability``.
With zero noise the reported pose is the exact truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.conventions import DEG2RAD, pose_matrix
from gaitsam.vision.camera import Camera
from gaitsam.vision.detect import marker_object_points


@dataclass
class CameraConfig:
    """One camera.

    Attributes
    ----------
    name : str
    position : list of 3 floats
        Optical centre in R0 (m).
    look_at : list of 3 floats
        A point on the optical axis (m).
    image_size : list of 2 ints
        Width, height (px).
    focal_px : float
        Focal length (px); 1400 px is a 1080p USB webcam with a 69° horizontal field.
    rate_hz : float
    start_time : float
        True time of the first capture (s).
    """

    name: str = "camera"
    position: list[float] = field(default_factory=lambda: [-2.0, 0.7, 0.3])
    look_at: list[float] = field(default_factory=lambda: [0.0, 0.5, 0.0])
    image_size: list[int] = field(default_factory=lambda: [1920, 1080])
    focal_px: float = 1400.0
    rate_hz: float = 60.0
    start_time: float = 0.0

    def w_T_camera(self) -> np.ndarray:
        """Camera pose in R0 (OpenCV camera frame: X right, Y down, Z along the optical axis)."""
        c = np.asarray(self.position, dtype=float)
        z = np.asarray(self.look_at, dtype=float) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 1.0, 0.0])
        if np.linalg.norm(x) < 1e-6:
            raise ValueError(f"camera {self.name}: look_at is straight up or down from position")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return pose_matrix(np.column_stack([x, y, z]), c)

    def camera(self, w_T_camera: np.ndarray | None = None) -> Camera:
        w, h = self.image_size
        K = np.array([[self.focal_px, 0.0, (w - 1) / 2.0], [0.0, self.focal_px, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        return Camera(
            camera_matrix=K,
            image_size=(w, h),
            name=self.name,
            w_T_camera=self.w_T_camera() if w_T_camera is None else w_T_camera,
        )


def default_cameras() -> list[CameraConfig]:
    """Two cameras 2 m behind the treadmill, either side of the walker, 0.7 m high."""
    return [
        CameraConfig(name="cam0", position=[-2.0, 0.7, -0.35], look_at=[0.0, 0.45, 0.0]),
        CameraConfig(name="cam1", position=[-2.0, 0.7, 0.35], look_at=[0.0, 0.45, 0.0], start_time=0.004),
    ]


@dataclass
class MarkerObservationConfig:
    """Detection and pose errors of the ArUco markers.

    Attributes
    ----------
    corner_noise_px : float
        Corner localisation noise of a face-on marker (px, per coordinate).
    obliquity_noise_gain : float
        ``k`` in ``σ = σ_0 (1 + k (1/cos θ − 1))``.
    max_view_angle_deg : float
        Beyond this angle between marker normal and camera ray the marker is lost.
    min_side_px : float
        Smallest detectable marker side (px).
    image_margin_px : float
        Corners closer than this to the image border are not detected.
    miss_probability : float
        Random missed detection of a visible marker.
    flip_probability : float
        Extra IPPE flips: the mirrored pose reported as the main solution.
    flip_resolved_probability : float
        Share of the natural IPPE flips (the mirrored solution fitting the noisy corners
        better) that the detection pipeline resolves, e.g. by temporal tracking.
    extrinsic_position_std, extrinsic_rotation_std_deg : float
        Error of the calibrated camera poses used to express marker poses in R0.
    timestamp_jitter_std : float
        Frame timestamp noise (s).
    drop_probability : float
        Dropped frames (the whole frame of one camera).
    exposure_time : float
        Exposure (s); 0 means no motion blur.  The frame time is mid-exposure.
    blur_noise_gain : float
        Relative corner-noise increase per pixel of blur.
    max_blur_px : float
        Markers blurred over more pixels than this are lost (0: no limit).
    limb_radius : float
        Radius (m) of the thigh and shank cylinders that occlude the other leg's markers;
        0 disables body occlusion.
    """

    corner_noise_px: float = 0.0
    obliquity_noise_gain: float = 0.0
    max_view_angle_deg: float = 90.0
    min_side_px: float = 0.0
    image_margin_px: float = 0.0
    miss_probability: float = 0.0
    flip_probability: float = 0.0
    flip_resolved_probability: float = 0.0
    extrinsic_position_std: float = 0.0
    extrinsic_rotation_std_deg: float = 0.0
    timestamp_jitter_std: float = 0.0
    drop_probability: float = 0.0
    exposure_time: float = 0.0
    blur_noise_gain: float = 0.0
    max_blur_px: float = 0.0
    limb_radius: float = 0.0


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distance between segments ``[p0, p1]`` and ``[q0, q1]`` (rows of (N, 3)),
    and the parameter ``s ∈ [0, 1]`` of the closest point on the first segment."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("ni,ni->n", d1, d1)
    e = np.einsum("ni,ni->n", d2, d2)
    f = np.einsum("ni,ni->n", d2, r)
    c = np.einsum("ni,ni->n", d1, r)
    b = np.einsum("ni,ni->n", d1, d2)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.where(denom > 1e-12, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / np.where(e > 1e-12, e, 1.0)
    # Clamp t and recompute s (Ericson, Real-Time Collision Detection, 5.1.9).
    t_c = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_c, np.clip((b * t_c - c) / np.where(a > 1e-12, a, 1.0), 0.0, 1.0), s)
    closest = (p0 + s[:, None] * d1) - (q0 + t_c[:, None] * d2)
    return np.linalg.norm(closest, axis=1), s


def occluded_by_limbs(
    camera_position: np.ndarray, marker_position: np.ndarray, limbs: list[tuple[np.ndarray, np.ndarray]], radius: float
) -> np.ndarray:
    """True where a limb cylinder (ends (N, 3) each) cuts the ray from the camera to the marker.

    The ray stops 2 cm short of the marker, so the limb the marker sits on never hides it.
    """
    n = marker_position.shape[0]
    cam = np.broadcast_to(camera_position, (n, 3))
    ray = marker_position - cam
    length = np.linalg.norm(ray, axis=1, keepdims=True)
    end = cam + ray * (1.0 - 0.02 / length)
    hidden = np.zeros(n, dtype=bool)
    for a, b in limbs:
        dist, _ = segment_distance(cam, end, a, b)
        hidden |= dist < radius
    return hidden


@dataclass
class CameraCapture:
    """The true and recorded times of one camera's frames."""

    frame: np.ndarray  # capture indices kept (dropped frames removed)
    t_true: np.ndarray
    t_recorded: np.ndarray


def capture_times(
    config: CameraConfig,
    obs: MarkerObservationConfig,
    duration: float,
    clock_offset: float,
    rng: np.random.Generator,
    drift_ppm: float = 0.0,
) -> CameraCapture:
    """True capture times in ``[0, duration)``, recorded (camera-clock) times and kept frames.

    Camera time = true time · (1 + drift) + offset + jitter.
    """
    period = 1.0 / config.rate_hz
    frame = np.arange(int(np.floor((duration - config.start_time) / period)) + 1)
    t_true = config.start_time + frame * period
    keep = t_true < duration
    jitter = np.clip(rng.normal(0.0, obs.timestamp_jitter_std, frame.size), -0.4 * period, 0.4 * period)
    dropped = rng.random(frame.size) < obs.drop_probability
    keep &= ~dropped
    recorded = t_true * (1.0 + 1e-6 * drift_ppm) + clock_offset + jitter
    return CameraCapture(frame=frame[keep], t_true=t_true[keep], t_recorded=recorded[keep])


def perturbed_extrinsics(w_T_camera: np.ndarray, obs: MarkerObservationConfig, rng: np.random.Generator) -> np.ndarray:
    """The camera pose calibration would report (a right perturbation of the truth)."""
    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, obs.extrinsic_rotation_std_deg * DEG2RAD, 3)).as_matrix()
    d[:3, 3] = rng.normal(0.0, obs.extrinsic_position_std, 3)
    return w_T_camera @ d


@dataclass
class MarkerRows:
    """Observations of one marker by one camera (rows of ``markers.csv``), pre-session."""

    index: np.ndarray  # which capture of the camera
    w_T_marker: np.ndarray
    reproj_error: np.ndarray
    w_T_alt: np.ndarray
    alt_reproj_error: np.ndarray
    corners: np.ndarray
    flipped: np.ndarray  # bool: the main pose is the mirrored one
    view_angle: np.ndarray  # rad, for every capture (seen or not)
    visible: np.ndarray  # bool, for every capture: geometry allowed detection
    blur_px: np.ndarray  # corner travel during the exposure, for every capture


def _project(K: np.ndarray, c_points: np.ndarray) -> np.ndarray:
    uvw = c_points @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def observe_marker(
    camera: Camera,
    w_T_camera_true: np.ndarray,
    w_T_camera_est: np.ndarray,
    w_T_marker: np.ndarray,
    marker_size: float,
    obs: MarkerObservationConfig,
    rng: np.random.Generator,
    exposure_poses: tuple[np.ndarray, np.ndarray] | None = None,
    occluded: np.ndarray | None = None,
) -> MarkerRows:
    """Simulate detection and pose estimation of one marker along ``w_T_marker`` (N, 4, 4).

    ``exposure_poses`` are the marker poses at the start and end of each exposure
    (for motion blur); without them there is no blur.  ``occluded`` (N,) marks the
    captures where the body hides the marker (:func:`occluded_by_limbs`).
    """
    n = w_T_marker.shape[0]
    K = camera.camera_matrix
    c_T_w = np.linalg.inv(w_T_camera_true)
    obj = marker_object_points(marker_size)

    def image_corners(W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c_T = c_T_w @ W
        pts = np.einsum("nij,kj->nki", c_T[:, :3, :3], obj) + c_T[:, None, :3, 3]
        front = np.all(pts[..., 2] > 0.05, axis=1)
        return c_T, _project(K, np.where(front[:, None, None], pts, 1.0)), front

    c_T_m, corners, in_front = image_corners(w_T_marker)
    blur = np.zeros(n)
    if exposure_poses is not None:
        _, start, front_a = image_corners(exposure_poses[0])
        _, end, front_b = image_corners(exposure_poses[1])
        blur = np.where(front_a & front_b, np.linalg.norm(end - start, axis=2).max(axis=1), np.inf)
    # Viewing angle: marker normal against the ray from the marker to the camera.
    normal_c = c_T_m[:, :3, 2]
    to_camera = -c_T_m[:, :3, 3]
    cos_view = np.einsum("ni,ni->n", normal_c, to_camera) / np.linalg.norm(to_camera, axis=1)
    view_angle = np.arccos(np.clip(cos_view, -1.0, 1.0))
    w, h = camera.image_size
    m = obs.image_margin_px
    inside = np.all((corners[..., 0] >= m) & (corners[..., 0] <= w - 1 - m), axis=1) & np.all(
        (corners[..., 1] >= m) & (corners[..., 1] <= h - 1 - m), axis=1
    )
    side = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=2).min(axis=1)
    visible = in_front & inside & (view_angle < obs.max_view_angle_deg * DEG2RAD) & (side >= obs.min_side_px)
    if obs.max_blur_px > 0:
        visible &= blur <= obs.max_blur_px
    if occluded is not None:
        visible &= ~occluded
    detected = visible & (rng.random(n) >= obs.miss_probability)
    idx = np.flatnonzero(detected)
    sigma = obs.corner_noise_px * (1.0 + obs.obliquity_noise_gain * (1.0 / np.maximum(cos_view, 1e-3) - 1.0))
    sigma = sigma * (1.0 + obs.blur_noise_gain * np.where(np.isfinite(blur), blur, 0.0))
    noisy = corners[idx] + rng.normal(size=(idx.size, 4, 2)) * sigma[idx, None, None]
    flip_extra = rng.random(idx.size) < obs.flip_probability
    resolve = rng.random(idx.size) < obs.flip_resolved_probability
    exact = obs.corner_noise_px == 0.0
    main = np.empty((idx.size, 4, 4))
    alt = np.full((idx.size, 4, 4), np.nan)
    err = np.zeros(idx.size)
    alt_err = np.full(idx.size, np.nan)
    flipped = np.zeros(idx.size, dtype=bool)
    for j, k in enumerate(idx):
        ok, rvecs, tvecs, errors = cv2.solvePnPGeneric(
            obj, noisy[j].reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        sols = [pose_matrix(cv2.Rodrigues(r)[0], tv.ravel()) for r, tv in zip(rvecs, tvecs)] if ok else []
        errs = [float(e) for e in np.asarray(errors).ravel()] if ok else []
        if exact:
            # Zero noise: report the exact pose; the IPPE solution farther from it is the alternative.
            truth = c_T_m[k]
            main[j], err[j] = truth, 0.0
            if len(sols) == 2:
                far = int(np.argmax([np.linalg.norm(S[:3, :3] - truth[:3, :3]) for S in sols]))
                alt[j], alt_err[j] = sols[far], errs[far]
        else:
            main[j], err[j] = sols[0], errs[0]
            if len(sols) > 1:
                alt[j], alt_err[j] = sols[1], errs[1]
            # The chosen solution is mirrored when its normal is closer to the other's truth.
            if len(sols) > 1:
                d_main = np.linalg.norm(sols[0][:3, 2] - c_T_m[k, :3, 2])
                d_alt = np.linalg.norm(sols[1][:3, 2] - c_T_m[k, :3, 2])
                flipped[j] = d_main > d_alt
                if flipped[j] and resolve[j]:
                    # The pipeline keeps the solution nearer the (tracked) previous pose.
                    main[j], alt[j] = alt[j].copy(), main[j].copy()
                    err[j], alt_err[j] = alt_err[j], err[j]
                    flipped[j] = False
        if flip_extra[j] and np.isfinite(alt[j]).all():
            main[j], alt[j] = alt[j].copy(), main[j].copy()
            err[j], alt_err[j] = alt_err[j], err[j]
            flipped[j] = not flipped[j]
    return MarkerRows(
        index=idx,
        w_T_marker=w_T_camera_est @ main,
        reproj_error=err,
        w_T_alt=np.einsum("ij,njk->nik", w_T_camera_est, alt),
        alt_reproj_error=alt_err,
        corners=noisy,
        flipped=flipped,
        view_angle=view_angle,
        visible=visible,
        blur_px=blur,
    )
