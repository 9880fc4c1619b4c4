"""Camera intrinsics: the pinhole model, ChArUco calibration and OpenCV YAML files.

A :class:`Camera` is OpenCV's pinhole model with Brown–Conrady distortion
(``camera_matrix`` K and ``dist_coeffs``), optionally with its pose in R0
(``w_T_camera``, see :mod:`gaitsam.vision.world`) and that pose's covariance.

Intrinsics come from views of a ChArUco board (Garrido-Jurado et al. 2014, Pattern
Recognit. 47:2280; Zhang 2000, IEEE TPAMI 22:1330): :class:`CameraCalibrator` detects the
chessboard corners, rejects blurred and too-oblique views, and runs
``cv2.calibrateCamera`` on the rest, reporting the RMS and per-view reprojection errors.

Files are OpenCV ``FileStorage`` YAML with the field names OpenCV's own samples use
(``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``,
``avg_reprojection_error``), so they load in any OpenCV program; gaitsam adds
``w_T_camera`` and ``w_T_camera_cov`` when the extrinsics are known.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gaitsam.io.atomic import atomic_write_text
from gaitsam.vision.dictionary import VisionError, get_dictionary


@dataclass
class Camera:
    """A calibrated camera.

    Attributes
    ----------
    camera_matrix : (3, 3) array
        Intrinsic matrix K (pixels).
    dist_coeffs : (n,) array
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]).
    image_size : (int, int)
        Image (width, height) in pixels.
    name : str
        Camera name used in the marker stream's ``camera`` column.
    rms : float or None
        RMS reprojection error of the calibration (px).
    w_T_camera : (4, 4) array or None
        Camera pose in R0 (camera frame: OpenCV's, X right, Y down, Z along the optical axis).
    w_T_camera_cov : (6, 6) array or None
        Covariance of ``w_T_camera`` as a right perturbation ``w_T_camera · Exp(ξ)``, with
        ξ = [ω; v] in GTSAM's Pose3 tangent order.
    """

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray = field(default_factory=lambda: np.zeros(5))
    image_size: tuple[int, int] = (1920, 1080)
    name: str = "camera"
    rms: float | None = None
    w_T_camera: np.ndarray | None = None
    w_T_camera_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.camera_matrix = np.asarray(self.camera_matrix, dtype=float).reshape(3, 3)
        self.dist_coeffs = np.asarray(self.dist_coeffs, dtype=float).ravel()
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        if self.w_T_camera is not None:
            self.w_T_camera = np.asarray(self.w_T_camera, dtype=float).reshape(4, 4)
        if self.w_T_camera_cov is not None:
            self.w_T_camera_cov = np.asarray(self.w_T_camera_cov, dtype=float).reshape(6, 6)

    @classmethod
    def from_fov(cls, image_size: tuple[int, int], horizontal_fov_deg: float, **kwargs) -> Camera:
        """An undistorted camera with square pixels and the principal point at the centre."""
        width, height = image_size
        f = 0.5 * width / np.tan(0.5 * np.deg2rad(horizontal_fov_deg))
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(camera_matrix=K, image_size=image_size, **kwargs)

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    def project(self, c_points: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(N, 2)`` of points ``(N, 3)`` given in the camera frame."""
        pts = np.asarray(c_points, dtype=np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.camera_matrix, self.dist_coeffs)
        return uv.reshape(-1, 2)

    def require_extrinsics(self, source: str = "camera") -> np.ndarray:
        """``w_T_camera``, or a :class:`VisionError` saying how to get it."""
        if self.w_T_camera is None:
            raise VisionError(
                f"{source}: camera {self.name!r} has no pose in R0 (w_T_camera); "
                "run `gaitsam world-frame` with a view of the floor marker first"
            )
        return self.w_T_camera

    # ------------------------------------------------------------------ files
    def to_yaml(self) -> str:
        """OpenCV FileStorage YAML text."""
        fs = cv2.FileStorage("camera.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
        fs.write("camera_name", self.name)
        fs.write("image_width", int(self.image_size[0]))
        fs.write("image_height", int(self.image_size[1]))
        fs.write("camera_matrix", self.camera_matrix)
        fs.write("distortion_coefficients", self.dist_coeffs.reshape(1, -1))
        if self.rms is not None:
            fs.write("avg_reprojection_error", float(self.rms))
        if self.w_T_camera is not None:
            fs.write("w_T_camera", self.w_T_camera)
        if self.w_T_camera_cov is not None:
            fs.write("w_T_camera_cov", self.w_T_camera_cov)
        return fs.releaseAndGetString()

    def save(self, path: str | Path) -> Path:
        """Write the camera as OpenCV YAML, atomically."""
        return atomic_write_text(path, self.to_yaml())

    @classmethod
    def load(cls, path: str | Path, name: str | None = None) -> Camera:
        """Read an OpenCV camera YAML (ours, or OpenCV's calibration samples' output).

        Raises
        ------
        VisionError
            Naming the file and the missing field, when the calibration is absent or incomplete.
        """
        path = Path(path)
        if not path.is_file():
            raise VisionError(
                f"camera calibration {path} not found; calibrate the camera with "
                "`gaitsam camera-calibrate IMAGES --board ... --out cam.yaml` first"
            )
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except cv2.error as e:
            raise VisionError(f"{path}: not an OpenCV YAML/XML file ({e.err})") from None
        try:
            if not fs.isOpened():
                raise VisionError(f"{path}: cannot be read as an OpenCV YAML/XML file")

            def matrix(key: str, required: bool) -> np.ndarray | None:
                node = fs.getNode(key)
                if node.empty():
                    if required:
                        raise VisionError(
                            f"{path}: missing field {key!r}; a camera file needs camera_matrix and "
                            "distortion_coefficients (re-run `gaitsam camera-calibrate`)"
                        )
                    return None
                return node.mat()

            K = matrix("camera_matrix", True)
            dist = matrix("distortion_coefficients", True)
            if K is None or K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise VisionError(f"{path}: camera_matrix must be a 3×3 matrix with positive fx, fy")
            width = fs.getNode("image_width")
            height = fs.getNode("image_height")
            image_size = (
                int(width.real()) if not width.empty() else round(2 * K[0, 2] + 1),
                int(height.real()) if not height.empty() else round(2 * K[1, 2] + 1),
            )
            rms_node = fs.getNode("avg_reprojection_error")
            name_node = fs.getNode("camera_name")
            camera_name = name or (name_node.string() if not name_node.empty() else path.stem)
            return cls(
                camera_matrix=K,
                dist_coeffs=np.zeros(5) if dist is None else dist.ravel(),
                image_size=image_size,
                name=camera_name,
                rms=None if rms_node.empty() else float(rms_node.real()),
                w_T_camera=matrix("w_T_camera", False),
                w_T_camera_cov=matrix("w_T_camera_cov", False),
            )
        finally:
            fs.release()


# --------------------------------------------------------------------------- ChArUco board
@dataclass(frozen=True)
class CharucoBoardSpec:
    """Layout of a printed ChArUco board.

    Attributes
    ----------
    squares_x, squares_y : int
        Chessboard squares along X and Y (e.g. 5 × 7).
    square_length, marker_length : float
        Side of a chessboard square and of an ArUco marker (m).
    dictionary : str
        Predefined dictionary name or custom dictionary YAML path.
    legacy_pattern : bool
        OpenCV < 4.6 boards with an even row count start with a marker in the
        bottom-left square; set this for boards printed by old OpenCV versions.
    """

    squares_x: int = 5
    squares_y: int = 7
    square_length: float = 0.04
    marker_length: float = 0.02
    dictionary: str = "DICT_6X6_250"
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise VisionError(f"ChArUco board needs at least 2×2 squares, got {self.squares_x}×{self.squares_y}")
        if not 0 < self.marker_length < self.square_length:
            raise VisionError(
                f"ChArUco board: marker_length ({self.marker_length}) must be positive and smaller than "
                f"square_length ({self.square_length}); both in metres"
            )

    @classmethod
    def parse(cls, text: str) -> CharucoBoardSpec:
        """From ``"5x7,0.04,0.02,DICT_6X6_250"`` or the path of a TOML file with a ``[board]`` table."""
        path = Path(text)
        if path.suffix.lower() == ".toml":
            if not path.is_file():
                raise VisionError(f"board file {path} not found")
            try:
                d = tomllib.loads(path.read_text(encoding="utf-8"))
            except tomllib.TOMLDecodeError as e:
                raise VisionError(f"{path}: not valid TOML ({e})") from None
            board = d.get("board", d)
            try:
                return cls(
                    squares_x=int(board["squares_x"]),
                    squares_y=int(board["squares_y"]),
                    square_length=float(board["square_length"]),
                    marker_length=float(board["marker_length"]),
                    dictionary=str(board.get("dictionary", "DICT_6X6_250")),
                    legacy_pattern=bool(board.get("legacy_pattern", False)),
                )
            except KeyError as e:
                raise VisionError(
                    f"{path}: [board] lacks {e.args[0]!r}; give squares_x, squares_y, square_length, "
                    "marker_length (m) and dictionary"
                ) from None
        parts = [p.strip() for p in text.split(",")]
        try:
            nx, ny = (int(v) for v in parts[0].lower().split("x"))
            return cls(nx, ny, float(parts[1]), float(parts[2]), parts[3] if len(parts) > 3 else "DICT_6X6_250")
        except (ValueError, IndexError):
            raise VisionError(
                f"cannot read board {text!r}; write SQUARESXxSQUARESY,SQUARE_M,MARKER_M[,DICTIONARY], "
                "e.g. 5x7,0.04,0.02,DICT_6X6_250, or give a .toml file with a [board] table"
            ) from None

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y),
            self.square_length,
            self.marker_length,
            get_dictionary(self.dictionary),
        )
        board.setLegacyPattern(self.legacy_pattern)
        return board


# --------------------------------------------------------------------------- calibration
def sharpness(gray: np.ndarray, points: np.ndarray | None = None) -> float:
    """Variance of the Laplacian (Pech-Pacheco et al. 2000) over the board's bounding box."""
    region = gray
    if points is not None and len(points) >= 2:
        x0, y0 = np.floor(points.reshape(-1, 2).min(axis=0)).astype(int)
        x1, y1 = np.ceil(points.reshape(-1, 2).max(axis=0)).astype(int)
        region = gray[max(y0, 0) : y1 + 1, max(x0, 0) : x1 + 1]
    return float(cv2.Laplacian(region, cv2.CV_64F).var())


def to_gray(image: np.ndarray) -> np.ndarray:
    """A single-channel 8-bit view of ``image`` (BGR or gray)."""
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


class CameraCalibrator:
    """Intrinsic calibration from ChArUco board views.

    Parameters
    ----------
    board : CharucoBoardSpec
    min_corners : int
        Views with fewer detected chessboard corners are rejected.
    min_sharpness : float
        Views whose Laplacian variance over the board is below this are rejected as blurred.
    max_obliquity_deg : float
        Views where the board normal is further than this from the line of sight are
        rejected (corners are then poorly localised), and the calibration is re-run.
    flags : int
        ``cv2.calibrateCamera`` flags.

    Attributes
    ----------
    camera_ : Camera
    rms_ : float
        RMS reprojection error over all used corners (px).
    per_view_errors_ : dict[str, float]
        RMS reprojection error of each used view (px).
    rejected_ : dict[str, str]
        Rejected view → reason.
    obliquity_deg_ : dict[str, float]
        Board obliquity of each used view.

    Notes
    -----
    Zhang's method (Zhang 2000) on ChArUco corners (Garrido-Jurado et al. 2014).
    """

    def __init__(
        self,
        board: CharucoBoardSpec,
        *,
        min_corners: int = 8,
        min_sharpness: float = 50.0,
        max_obliquity_deg: float = 75.0,
        flags: int = 0,
    ) -> None:
        self.board = board
        self.min_corners = min_corners
        self.min_sharpness = min_sharpness
        self.max_obliquity_deg = max_obliquity_deg
        self.flags = flags

    def calibrate(self, views: Iterable[tuple[str, np.ndarray]], name: str = "camera") -> CameraCalibrator:
        """Calibrate from ``(view name, image)`` pairs; returns ``self``."""
        board = self.board.board()
        detector = cv2.aruco.CharucoDetector(board)
        object_points: dict[str, np.ndarray] = {}
        image_points: dict[str, np.ndarray] = {}
        self.rejected_ = {}
        image_size = None
        for view, image in views:
            gray = to_gray(image)
            size = (gray.shape[1], gray.shape[0])
            if image_size is None:
                image_size = size
            elif size != image_size:
                self.rejected_[view] = f"image size {size} differs from the first view's {image_size}"
                continue
            corners, ids, _, _ = detector.detectBoard(gray)
            n = 0 if ids is None else len(ids)
            if n < self.min_corners:
                self.rejected_[view] = f"only {n} ChArUco corners found (need {self.min_corners})"
                continue
            s = sharpness(gray, corners)
            if s < self.min_sharpness:
                self.rejected_[view] = f"blurred (Laplacian variance {s:.1f} < {self.min_sharpness})"
                continue
            obj, img = board.matchImagePoints(corners, ids)
            object_points[view] = obj.reshape(-1, 3).astype(np.float32)
            image_points[view] = img.reshape(-1, 2).astype(np.float32)
        if image_size is None:
            raise VisionError("no calibration images were given")
        while True:
            if len(object_points) < 3:
                raise VisionError(
                    f"only {len(object_points)} usable board views (need ≥ 3); rejected: "
                    + "; ".join(f"{k}: {v}" for k, v in self.rejected_.items())
                )
            names = list(object_points)
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
                [object_points[k] for k in names],
                [image_points[k] for k in names],
                image_size,
                None,
                None,
                flags=self.flags,
            )
            obliquity = {}
            for k, rvec, tvec in zip(names, rvecs, tvecs, strict=True):
                R, _ = cv2.Rodrigues(rvec)
                centre = R @ object_points[k].mean(axis=0) + tvec.ravel()
                normal = R[:, 2]
                cos = abs(normal @ centre) / np.linalg.norm(centre)
                obliquity[k] = float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))
            too_oblique = [k for k in names if obliquity[k] > self.max_obliquity_deg]
            if not too_oblique:
                break
            for k in too_oblique:
                self.rejected_[k] = f"too oblique ({obliquity[k]:.0f}° > {self.max_obliquity_deg:.0f}°)"
                del object_points[k], image_points[k]
        self.per_view_errors_ = {}
        for k, rvec, tvec in zip(names, rvecs, tvecs, strict=True):
            projected, _ = cv2.projectPoints(object_points[k], rvec, tvec, K, dist)
            residual = projected.reshape(-1, 2) - image_points[k]
            self.per_view_errors_[k] = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        self.obliquity_deg_ = obliquity
        self.rms_ = float(rms)
        self.camera_ = Camera(camera_matrix=K, dist_coeffs=dist.ravel(), image_size=image_size, name=name, rms=rms)
        return self


def read_images(paths: Iterable[str | Path]) -> Iterator[tuple[str, np.ndarray]]:
    """``(file name, image)`` for each image file; unreadable files raise :class:`VisionError`."""
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise VisionError(f"image {path} not found")
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise VisionError(f"{path}: cannot be decoded as an image (corrupt, or not an image file)")
        yield path.name, image
