"""Synthetic camera images of ArUco markers with known poses, and a video writer.

The simulator and the tests use this to produce the same raw input a lab would
record: each marker's texture (``cv2.aruco.generateImageMarker`` with a white quiet
zone) is warped by the homography that maps its printed square onto the projection
of its four 3D corners (``cv2.projectPoints``, so lens distortion moves the corners;
inside a 3.6 cm marker the distortion is treated as locally projective).  Edges are
blurred by a Gaussian point-spread function (``blur_sigma``, 0.5 px) and anti-aliased by warping a supersampled patch around each marker and averaging it
down, which keeps the corner positions unbiased to a few hundredths of a pixel.

Markers facing away from the camera, behind it or outside the image are not drawn;
a depth buffer makes nearer surfaces (a marker and its white margin) hide farther ones.

Example
-------
>>> camera = Camera.from_fov((1920, 1080), 70.0, w_T_camera=w_T_camera)
>>> image = render_markers(camera, {0: w_T_marker0}, 0.036, "DICT_4X4_50")
>>> with VideoWriter("cam1.avi", fps=60.0, image_size=(1920, 1080)) as video:
...     video.write(image, t=0.0)
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from gaitsam.io.atomic import atomic_write_text
from gaitsam.vision.camera import Camera
from gaitsam.vision.detect import marker_object_points
from gaitsam.vision.dictionary import VisionError, dictionary_size, get_dictionary

_NEAR_PLANE_M = 0.05


def marker_texture(
    dictionary: cv2.aruco.Dictionary, marker_id: int, *, pixels_per_bit: int = 16, quiet_zone_bits: int = 1
) -> np.ndarray:
    """Gray texture of one marker: black border + bits, surrounded by a white quiet zone."""
    if not 0 <= marker_id < dictionary_size(dictionary):
        raise VisionError(f"marker id {marker_id} is not in the dictionary (0..{dictionary_size(dictionary) - 1})")
    bits = dictionary.markerSize + 2
    marker = cv2.aruco.generateImageMarker(dictionary, int(marker_id), bits * pixels_per_bit, borderBits=1)
    pad = quiet_zone_bits * pixels_per_bit
    return cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """``w_T_camera`` of a camera at ``eye`` looking at ``target`` (OpenCV axes: X right, Y down, Z ahead).

    ``up`` is the world direction that appears up in the image (R0's +Y by default).
    """
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise VisionError("look_at: the viewing direction is parallel to 'up'; choose another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


def camera_T_world(camera: Camera) -> np.ndarray:
    """Inverse of ``camera.w_T_camera`` (identity when the camera has no extrinsics: world = camera)."""
    if camera.w_T_camera is None:
        return np.eye(4)
    return np.linalg.inv(camera.w_T_camera)


def marker_visible(camera: Camera, c_T_marker: np.ndarray, marker_size: float, *, margin_px: float = 2.0) -> bool:
    """True when the marker's face is towards the camera and its corners are in the image."""
    corners = (c_T_marker[:3, :3] @ marker_object_points(marker_size).T).T + c_T_marker[:3, 3]
    if np.any(corners[:, 2] < _NEAR_PLANE_M):
        return False
    # Back-face culling: the face normal (+Z) must point towards the camera centre.
    if float(c_T_marker[:3, 2] @ c_T_marker[:3, 3]) >= 0.0:
        return False
    uv = camera.project(corners)
    width, height = camera.image_size
    return bool(
        np.all(uv[:, 0] >= margin_px)
        and np.all(uv[:, 0] <= width - 1 - margin_px)
        and np.all(uv[:, 1] >= margin_px)
        and np.all(uv[:, 1] <= height - 1 - margin_px)
    )


def project_marker_corners(camera: Camera, w_T_marker: np.ndarray, marker_size: float) -> np.ndarray:
    """True pixel corners ``(4, 2)`` of a marker, in ArUco order."""
    c_T_marker = camera_T_world(camera) @ np.asarray(w_T_marker, dtype=float)
    corners = (c_T_marker[:3, :3] @ marker_object_points(marker_size).T).T + c_T_marker[:3, 3]
    return camera.project(corners)


def _background(background, image_size: tuple[int, int]) -> np.ndarray:
    width, height = image_size
    if background is None:
        return np.full((height, width), 150.0, dtype=np.float32)
    if np.isscalar(background):
        return np.full((height, width), float(background), dtype=np.float32)
    image = np.asarray(background)
    if image.ndim == 3:
        image = cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_BGR2GRAY)
    if image.shape != (height, width):
        raise VisionError(f"background is {image.shape[1]}×{image.shape[0]}, the camera image is {width}×{height}")
    return image.astype(np.float32)


def render_markers(
    camera: Camera,
    w_T_markers: dict[int, np.ndarray],
    marker_size: float,
    dictionary: str | cv2.aruco.Dictionary,
    image_size: tuple[int, int] | None = None,
    background: float | np.ndarray | None = None,
    *,
    marker_sizes: dict[int, float] | None = None,
    supersample: int = 4,
    quiet_zone_bits: int = 1,
    blur_sigma: float = 0.5,
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
    color: bool = True,
) -> np.ndarray:
    """Render ArUco markers at known world poses as seen by ``camera``.

    Parameters
    ----------
    camera : Camera
        Intrinsics and ``w_T_camera`` (if absent, the poses are taken in the camera frame).
    w_T_markers : dict[int, (4, 4) array]
        Marker id → marker pose in R0 (marker frame: ArUco's, Z out of the face).
    marker_size : float
        Printed side of the black square (m); ``marker_sizes`` overrides it per id.
    dictionary : str or cv2.aruco.Dictionary
    image_size : (width, height), optional
        Defaults to ``camera.image_size``.
    background : float or image, optional
        Gray level (default 150) or an image of the right size.
    supersample : int
        Supersampling factor of the anti-aliased warp.
    blur_sigma : float
        Standard deviation (px) of a Gaussian point-spread function: real lenses and
        sensors are never sharper than about half a pixel.
    noise_std : float
        Standard deviation of additive Gaussian pixel noise (gray levels).
    color : bool
        Return BGR (for video writers) rather than gray.

    Returns
    -------
    uint8 image, ``(height, width, 3)`` if ``color`` else ``(height, width)``.
    """
    if isinstance(dictionary, str | Path):
        dictionary = get_dictionary(dictionary)
    image_size = tuple(image_size or camera.image_size)
    if image_size != camera.image_size:
        raise VisionError(f"image_size {image_size} differs from the camera's calibrated size {camera.image_size}")
    width, height = image_size
    canvas = _background(background, image_size)
    depth = np.full(canvas.shape, np.inf, dtype=np.float32)
    drawn = None  # union box of the drawn patches
    K_inv = np.linalg.inv(camera.camera_matrix)
    c_T_w = camera_T_world(camera)
    sizes = marker_sizes or {}
    visible = []
    for marker_id, w_T_marker in w_T_markers.items():
        c_T_marker = c_T_w @ np.asarray(w_T_marker, dtype=float)
        size = float(sizes.get(marker_id, marker_size))
        if marker_visible(camera, c_T_marker, size, margin_px=0.0):
            visible.append((float(np.linalg.norm(c_T_marker[:3, 3])), int(marker_id), c_T_marker, size))
    # Farthest first, so that nearer markers cover them.
    for _, marker_id, c_T_marker, size in sorted(visible, key=lambda v: -v[0]):
        texture = marker_texture(dictionary, marker_id, quiet_zone_bits=quiet_zone_bits)
        bits = dictionary.markerSize + 2
        outer = size * (bits + 2 * quiet_zone_bits) / bits
        corners = (c_T_marker[:3, :3] @ marker_object_points(outer).T).T + c_T_marker[:3, 3]
        if np.any(corners[:, 2] < _NEAR_PLANE_M):
            continue
        dst = camera.project(corners)
        x0 = int(np.floor(dst[:, 0].min())) - 1
        y0 = int(np.floor(dst[:, 1].min())) - 1
        x1 = int(np.ceil(dst[:, 0].max())) + 2
        y1 = int(np.ceil(dst[:, 1].max())) + 2
        x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        if x1c <= x0c or y1c <= y0c:
            continue
        n = texture.shape[0]
        # Pixel-centre convention: texture pixel i covers [i − ½, i + ½]; likewise in the image,
        # and a supersampled patch pixel j is at image coordinate (j + ½)/s − ½ + x0c.
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], dtype=np.float32)
        s = int(supersample)
        dst_patch = ((dst - [x0c, y0c]) + 0.5) * s - 0.5
        H = cv2.getPerspectiveTransform(src, dst_patch.astype(np.float32))
        patch_size = ((x1c - x0c) * s, (y1c - y0c) * s)
        patch = cv2.warpPerspective(
            texture.astype(np.float32), H, patch_size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        mask = cv2.warpPerspective(
            np.ones_like(texture, dtype=np.float32), H, patch_size, flags=cv2.INTER_LINEAR, borderValue=0.0
        )
        if s > 1:
            patch = cv2.resize(patch, (x1c - x0c, y1c - y0c), interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask, (x1c - x0c, y1c - y0c), interpolation=cv2.INTER_AREA)
        # Z-buffer: the depth of the marker plane along each pixel's ray (pinhole, ignoring
        # distortion inside the patch), so that markers that touch or interpenetrate, like a
        # bracelet's side markers behind the central one's margin, occlude correctly.
        us, vs = np.meshgrid(np.arange(x0c, x1c, dtype=float), np.arange(y0c, y1c, dtype=float))
        rays = K_inv @ np.stack([us.ravel(), vs.ravel(), np.ones(us.size)])
        normal, origin = c_T_marker[:3, 2], c_T_marker[:3, 3]
        z = ((normal @ origin) / (normal @ rays)).reshape(us.shape).astype(np.float32)
        zroi = depth[y0c:y1c, x0c:x1c]
        nearer = (z < zroi).astype(np.float32)
        roi = canvas[y0c:y1c, x0c:x1c]
        canvas[y0c:y1c, x0c:x1c] = roi * (1.0 - mask * nearer) + patch * nearer
        depth[y0c:y1c, x0c:x1c] = np.where((nearer > 0) & (mask > 0.5), z, zroi)
        if drawn is None:
            drawn = [x0c, y0c, x1c, y1c]
        else:
            drawn = [min(drawn[0], x0c), min(drawn[1], y0c), max(drawn[2], x1c), max(drawn[3], y1c)]
    if blur_sigma > 0.0 and drawn is not None:
        # Blur where markers were drawn (the background is taken as already camera-like).
        m = int(np.ceil(4 * blur_sigma)) + 1
        x0, y0 = max(drawn[0] - m, 0), max(drawn[1] - m, 0)
        x1, y1 = min(drawn[2] + m, width), min(drawn[3] + m, height)
        canvas[y0:y1, x0:x1] = cv2.GaussianBlur(canvas[y0:y1, x0:x1], (0, 0), blur_sigma)
    if noise_std > 0.0:
        rng = rng or np.random.default_rng()
        canvas += rng.standard_normal(canvas.shape, dtype=np.float32) * np.float32(noise_std)
    canvas += np.float32(0.5)  # round to nearest on the conversion below
    np.clip(canvas, 0.0, 255.0, out=canvas)
    image = canvas.astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if color else image


# --------------------------------------------------------------------------- video
class VideoWriter:
    """Write frames to a video file atomically, with an optional sidecar timestamp CSV.

    The video is written to a temporary sibling and renamed into place by
    :meth:`close`; if the ``with`` body raises, nothing is left behind.  When frames
    are written with their capture time ``t``, a sidecar ``<stem>.timestamps.csv``
    (columns ``frame,t``) is written beside the video, as recording software does;
    :class:`gaitsam.vision.video.VideoReader` reads it (and detects dropped frames
    from its gaps).

    Parameters
    ----------
    path : path
        Output file; the container follows the suffix (``.avi`` for MJPG / FFV1).
    fps : float
    image_size : (width, height)
    fourcc : str
        ``"MJPG"`` (default: fast to decode), ``"FFV1"`` (lossless) or ``"mp4v"``.
    quality : int, optional
        JPEG quality (0–100) of MJPG; default: FFmpeg's, about what USB webcams stream.
    """

    def __init__(
        self,
        path: str | Path,
        fps: float,
        image_size: tuple[int, int],
        *,
        fourcc: str = "MJPG",
        quality: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.fps = float(fps)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=self.path.suffix, dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        code = cv2.VideoWriter_fourcc(*fourcc)
        if quality is not None and fourcc == "MJPG":
            # FFmpeg's writer ignores the quality property; OpenCV's own MJPEG writer honours it.
            self._writer = cv2.VideoWriter(str(self._tmp), cv2.CAP_OPENCV_MJPEG, code, self.fps, self.image_size)
            self._writer.set(cv2.VIDEOWRITER_PROP_QUALITY, int(quality))
        else:
            self._writer = cv2.VideoWriter(str(self._tmp), code, self.fps, self.image_size)
        if not self._writer.isOpened():
            self._tmp.unlink(missing_ok=True)
            raise VisionError(f"{self.path}: cannot open a {fourcc} video writer for this container")
        self.times: list[float] = []
        self.frame_count = 0

    def write(self, image: np.ndarray, t: float | None = None) -> None:
        """Append one frame (BGR or gray, of ``image_size``), with its capture time if known."""
        if image.shape[1] != self.image_size[0] or image.shape[0] != self.image_size[1]:
            raise VisionError(f"frame is {image.shape[1]}×{image.shape[0]}, the video is {self.image_size}")
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        self._writer.write(image)
        if t is not None:
            self.times.append(float(t))
        self.frame_count += 1

    @property
    def sidecar_path(self) -> Path:
        return self.path.with_name(self.path.stem + ".timestamps.csv")

    def close(self) -> Path:
        """Finish the file and move it into place; returns its path."""
        self._writer.release()
        if self.times:
            if len(self.times) != self.frame_count:
                raise VisionError(f"{self.path}: give t for every frame or for none")
            rows = "".join(f"{i},{t:.9f}\n" for i, t in enumerate(self.times))
            atomic_write_text(self.sidecar_path, "frame,t\n" + rows)
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.release()
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
