"""ArUco marker detection and per-marker pose with both IPPE solutions.

Each detected marker gives its id, its four corners, and the two poses
``SOLVEPNP_IPPE_SQUARE`` returns for a square seen through a pinhole camera
(Collins & Bartoli 2014, "Infinitesimal Plane-based Pose Estimation", IJCV
109:252): the best and the alternative, with their reprojection errors.  A small
marker seen nearly face-on has two poses that explain its corners almost equally
well, mirrored about the line of sight (the "flip"); the estimators resolve it
against their prediction (DESIGN.md, marker factor), so both are kept.

Marker frame (gaitsam.conventions): origin at the marker centre, X to the right of
the printed image, Y up it, Z out of the face.  ArUco's corner order is top-left,
top-right, bottom-right, bottom-left, which is IPPE_SQUARE's object-point order.

Bracelet definition file (TOML)::

    dictionary = "DICT_4X4_50"   # or a custom dictionary YAML path
    marker_size = 0.036          # printed black square side (m)

    [units.sacrum]
    central = 0
    left = 1
    right = 2
    # marker_size = 0.036        # optional per-unit override

    [units.heel_r]
    ...
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gaitsam.conventions import MARKER_ROLES, MARKER_SIZE_M, UNIT_NAMES, pose_matrix
from gaitsam.vision.camera import Camera, to_gray
from gaitsam.vision.dictionary import VisionError, get_dictionary


def marker_object_points(marker_size: float) -> np.ndarray:
    """The 4 corners ``(4, 3)`` of a square marker in its own frame, in ArUco / IPPE_SQUARE order."""
    h = 0.5 * marker_size
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass
class MarkerDetection:
    """One marker seen in one image.

    Attributes
    ----------
    marker_id : int
    corners : (4, 2) array
        Pixel corners in ArUco order (top-left, top-right, bottom-right, bottom-left).
    c_T_marker : (4, 4) array
        Best IPPE pose of the marker in the camera frame.
    reproj_error : float
        RMS corner reprojection error of ``c_T_marker`` (px).
    c_T_marker_alt : (4, 4) array
        The second IPPE solution (the flip).
    alt_reproj_error : float
        Its RMS reprojection error (px).
    """

    marker_id: int
    corners: np.ndarray
    c_T_marker: np.ndarray
    reproj_error: float
    c_T_marker_alt: np.ndarray
    alt_reproj_error: float


CORNER_REFINEMENTS: tuple[str, ...] = ("edges", "subpix", "contour", "apriltag", "none")
"""``edges``: gaitsam's sub-pixel edge-line fit (:func:`refine_corners_edges`); the others are OpenCV's."""


def default_detector_parameters(corner_refinement: str = "edges") -> cv2.aruco.DetectorParameters:
    """OpenCV's defaults with the requested corner refinement.

    ``"edges"`` leaves OpenCV's corners unrefined (they are refined afterwards by
    :func:`refine_corners_edges`).
    """
    params = cv2.aruco.DetectorParameters()
    methods = {
        "edges": cv2.aruco.CORNER_REFINE_NONE,
        "none": cv2.aruco.CORNER_REFINE_NONE,
        "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
        "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
        "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    }
    if corner_refinement not in methods:
        raise VisionError(f"unknown corner refinement {corner_refinement!r}; use one of {CORNER_REFINEMENTS}")
    params.cornerRefinementMethod = methods[corner_refinement]
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    return params


def _line_intersection(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> np.ndarray | None:
    A = np.column_stack([d1, -d2])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    s = np.linalg.solve(A, p2 - p1)
    return p1 + s[0] * d1


def refine_corners_edges(
    gray: np.ndarray,
    corners: np.ndarray,
    bits: int,
    *,
    samples: int = 16,
    iterations: int = 3,
    profile_bits: float = 0.55,
) -> np.ndarray:
    """Sub-pixel corners as intersections of the marker's four fitted edge lines.

    OpenCV's ``cornerSubPix`` assumes a saddle (chessboard) corner and is biased by up
    to half a pixel on an ArUco marker's convex L-shaped corners, which at 25 px per side
    costs centimetres of depth.  Here, along each side, intensity profiles across the
    black-border/white-margin edge give sub-pixel edge points at the half-contrast
    crossing; a total-least-squares line is fitted to each side and adjacent lines are
    intersected (the line-fitting idea of ArUco's contour refinement, Garrido-Jurado et
    al. 2014, at sub-pixel rather than pixel resolution).

    Parameters
    ----------
    gray : image
    corners : (4, 2) array
        Initial corners in ArUco order.
    bits : int
        Bits per marker side including the black border (``markerSize + 2``); bounds the
        profile length to stay inside the black border.

    Returns
    -------
    (4, 2) float32 array; the input corners where the refinement is not well posed.
    """
    from scipy.ndimage import map_coordinates

    image = gray.astype(np.float32, copy=False)
    c = np.asarray(corners, dtype=float).reshape(4, 2).copy()
    for _ in range(iterations):
        centre = c.mean(axis=0)
        lengths = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)  # edge i joins corner i to i + 1
        side = float(np.mean(lengths))
        points, directions = [], []
        for i in range(4):
            a, b = c[i], c[(i + 1) % 4]
            length = lengths[i]
            if length < 4.0:
                return np.asarray(corners, dtype=np.float32).reshape(4, 2)
            # Across edge i the border is one bit of the two adjacent edges' length: a
            # foreshortened marker has thinner borders in one direction than the other.
            bit = 0.5 * (lengths[i - 1] + lengths[(i + 1) % 4]) / bits
            half = float(np.clip(profile_bits * bit, 1.0, 8.0))
            offsets = np.linspace(-half, half, int(np.ceil(8 * half)) + 1)
            d = (b - a) / length
            normal = np.array([d[1], -d[0]])
            if normal @ (0.5 * (a + b) - centre) < 0:
                normal = -normal  # outwards: from the black border to the white margin
            along = a + np.linspace(0.15, 0.85, samples)[:, None] * (b - a)
            xy = along[:, None, :] + offsets[None, :, None] * normal
            v = map_coordinates(image, [xy[..., 1], xy[..., 0]], order=1, mode="nearest")
            lo = v[:, :2].mean(axis=1)
            hi = v[:, -2:].mean(axis=1)
            # Edge position by the area under the normalised profile: for a step at e,
            # ∫_{-h}^{h} u ds = h − e.  Unlike the half-level crossing of the interpolated
            # profile, this is unbiased for area-sampled pixels at any sub-pixel phase.
            contrast = hi - lo
            ok = contrast > 10.0
            u = np.clip((v[ok] - lo[ok, None]) / contrast[ok, None], 0.0, 1.0)
            e = offsets[-1] - np.trapezoid(u, offsets, axis=1)
            edge_points = list(along[ok] + e[:, None] * normal)
            if len(edge_points) < 4:
                return np.asarray(corners, dtype=np.float32).reshape(4, 2)
            pts = np.asarray(edge_points)
            mean = pts.mean(axis=0)
            _, _, vt = np.linalg.svd(pts - mean)
            direction = vt[0]
            residual = (pts - mean) @ vt[1]
            keep = np.abs(residual) <= max(3.0 * np.median(np.abs(residual)) * 1.4826, 0.05)
            if keep.sum() >= 4 and not keep.all():
                mean = pts[keep].mean(axis=0)
                _, _, vt = np.linalg.svd(pts[keep] - mean)
                direction = vt[0]
            points.append(mean)
            directions.append(direction)
        new = np.empty_like(c)
        for i in range(4):
            x = _line_intersection(points[i - 1], directions[i - 1], points[i], directions[i])
            if x is None or np.linalg.norm(x - c[i]) > 0.25 * side:
                return np.asarray(corners, dtype=np.float32).reshape(4, 2)
            new[i] = x
        c = new
    return c.astype(np.float32)


def marker_poses(
    corners: np.ndarray, marker_size: float, camera: Camera
) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Both IPPE_SQUARE poses of one marker: ``(c_T_best, err_best, c_T_alt, err_alt)``."""
    image_points = np.ascontiguousarray(corners, dtype=np.float64).reshape(4, 1, 2)
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(
        marker_object_points(marker_size),
        image_points,
        camera.camera_matrix,
        camera.dist_coeffs,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    poses = [pose_matrix(cv2.Rodrigues(r)[0], t.ravel()) for r, t in zip(rvecs, tvecs, strict=True)]
    errs = [float(e) for e in np.asarray(errors).ravel()]
    if n == 1:  # degenerate: IPPE returned a single solution; report it twice rather than invent one
        poses.append(poses[0])
        errs.append(errs[0])
    order = np.argsort(errs[:2])
    best, alt = int(order[0]), int(order[1])
    return poses[best], errs[best], poses[alt], errs[alt]


class MarkerDetector:
    """Detect ArUco markers and estimate their poses in one camera.

    Parameters
    ----------
    camera : Camera
    dictionary : str or cv2.aruco.Dictionary
    marker_size : float
        Printed side (m) of markers not listed in ``marker_sizes``.
    marker_sizes : dict[int, float], optional
        Per-id sizes (e.g. a large wand or floor marker beside the 3.6 cm bracelet markers).
    ids : set of int, optional
        Only these ids are reported (others are ignored, not fabricated into rows).
    corner_refinement : str
        ``"edges"`` (default, :func:`refine_corners_edges`), or OpenCV's ``"subpix"``,
        ``"contour"``, ``"apriltag"``, or ``"none"``.
    downscale : float
        Detect on an image shrunk by this factor, then refine the corners at full
        resolution (``cornerSubPix``): 1080p detection is several times faster at 2.
    parameters : cv2.aruco.DetectorParameters, optional
        Overrides the defaults entirely.

    Attributes
    ----------
    detections_ : list[MarkerDetection]
        Result of the last :meth:`detect`.
    rejected_count_ : int
        Candidate squares that decoded to no known marker in the last image.
    """

    def __init__(
        self,
        camera: Camera,
        dictionary: str | cv2.aruco.Dictionary,
        marker_size: float = MARKER_SIZE_M,
        *,
        marker_sizes: dict[int, float] | None = None,
        ids: set[int] | None = None,
        corner_refinement: str = "edges",
        downscale: float = 1.0,
        parameters: cv2.aruco.DetectorParameters | None = None,
    ) -> None:
        self.camera = camera
        self.dictionary = get_dictionary(dictionary) if isinstance(dictionary, str | Path) else dictionary
        self.marker_size = float(marker_size)
        self.marker_sizes = dict(marker_sizes or {})
        self.ids = None if ids is None else {int(i) for i in ids}
        self.corner_refinement = corner_refinement
        self.downscale = float(downscale)
        if self.downscale < 1.0:
            raise VisionError(f"downscale must be ≥ 1, got {downscale}")
        if parameters is None:
            # With downscaling the refinement happens at full resolution below.
            parameters = default_detector_parameters("none" if self.downscale > 1.0 else corner_refinement)
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, parameters)

    def size_of(self, marker_id: int) -> float:
        return float(self.marker_sizes.get(int(marker_id), self.marker_size))

    def detect_corners(self, image: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Raw ArUco detection: list of (4, 2) corner arrays and their ids."""
        gray = to_gray(image)
        if self.downscale > 1.0:
            small = cv2.resize(
                gray,
                (round(gray.shape[1] / self.downscale), round(gray.shape[0] / self.downscale)),
                interpolation=cv2.INTER_AREA,
            )
            corners, ids, rejected = self._detector.detectMarkers(small)
        else:
            corners, ids, rejected = self._detector.detectMarkers(gray)
        self.rejected_count_ = len(rejected)
        if ids is None or len(ids) == 0:
            return [], np.zeros(0, dtype=int)
        ids = ids.ravel().astype(int)
        out = [np.asarray(c, dtype=np.float32).reshape(4, 2) for c in corners]
        if self.downscale > 1.0:
            # Back to full-resolution pixel coordinates (pixel-centre convention).
            s = self.downscale
            out = [(c + 0.5) * s - 0.5 for c in out]
        if self.corner_refinement == "edges":
            bits = self.dictionary.markerSize + 2
            out = [refine_corners_edges(gray, c, bits) for c in out]
        elif self.downscale > 1.0 and self.corner_refinement != "none":
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.01)
            for c in out:
                side = float(np.min(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
                win = int(max(2, min(round(self.downscale * 3), side / 4)))
                cv2.cornerSubPix(gray, c.reshape(-1, 1, 2), (win, win), (-1, -1), criteria)
        return out, ids

    def detect(self, image: np.ndarray) -> MarkerDetector:
        """Detect markers and estimate both IPPE poses of each; results in ``detections_``."""
        corners, ids = self.detect_corners(image)
        detections = []
        seen: set[int] = set()
        for c, marker_id in zip(corners, ids, strict=True):
            if self.ids is not None and marker_id not in self.ids:
                continue
            if marker_id in seen:
                # The same id twice in one image is a misdetection or a duplicated print:
                # neither copy can be trusted, so both are dropped.
                detections = [d for d in detections if d.marker_id != marker_id]
                continue
            seen.add(marker_id)
            best, err, alt, alt_err = marker_poses(c, self.size_of(marker_id), self.camera)
            detections.append(MarkerDetection(int(marker_id), c.astype(float), best, err, alt, alt_err))
        self.detections_ = detections
        return self


# --------------------------------------------------------------------------- bracelets
@dataclass
class BraceletMap:
    """ArUco id → (unit, role), the dictionary and the marker sizes of the bracelets.

    Attributes
    ----------
    markers : dict[int, tuple[str, str]]
    dictionary : str
    marker_size : float
        Default printed side (m).
    marker_sizes : dict[int, float]
        Per-id sizes where they differ.
    """

    markers: dict[int, tuple[str, str]]
    dictionary: str = "DICT_4X4_50"
    marker_size: float = MARKER_SIZE_M
    marker_sizes: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for marker_id, (unit, role) in self.markers.items():
            if unit not in UNIT_NAMES:
                raise VisionError(f"bracelet marker {marker_id}: unknown unit {unit!r}; use one of {UNIT_NAMES}")
            if role not in MARKER_ROLES:
                raise VisionError(f"bracelet marker {marker_id}: unknown role {role!r}; use one of {MARKER_ROLES}")

    @classmethod
    def load(cls, path: str | Path) -> BraceletMap:
        """Read a bracelet TOML (module docstring) or a subject TOML (its ``marker_ids``)."""
        path = Path(path)
        if not path.is_file():
            raise VisionError(f"bracelet definition file {path} not found")
        try:
            d = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise VisionError(f"{path}: not valid TOML ({e})") from None
        if "skeleton" in d:
            from gaitsam.subject import Subject

            subject = Subject.from_dict(d, source=str(path))
            return cls.from_subject(subject, dictionary=str(d.get("dictionary", "DICT_4X4_50")))
        units = d.get("units")
        if not isinstance(units, dict) or not units:
            raise VisionError(
                f"{path}: no [units.<name>] tables; each unit lists its marker ids, e.g. "
                "[units.sacrum] central = 0, left = 1, right = 2"
            )
        default_size = float(d.get("marker_size", MARKER_SIZE_M))
        markers: dict[int, tuple[str, str]] = {}
        sizes: dict[int, float] = {}
        for unit, table in units.items():
            for role, value in table.items():
                if role == "marker_size":
                    continue
                if role not in MARKER_ROLES:
                    raise VisionError(f"{path}: units.{unit}.{role}: unknown role; use one of {MARKER_ROLES}")
                try:
                    marker_id = int(value)
                except (TypeError, ValueError):
                    raise VisionError(f"{path}: units.{unit}.{role} = {value!r} is not an integer marker id") from None
                if marker_id in markers:
                    raise VisionError(
                        f"{path}: marker id {marker_id} is used twice ({markers[marker_id]} and {(unit, role)})"
                    )
                markers[marker_id] = (unit, role)
                if "marker_size" in table:
                    sizes[marker_id] = float(table["marker_size"])
        bracelets = cls(markers, str(d.get("dictionary", "DICT_4X4_50")), default_size, sizes)
        try:
            get_dictionary(bracelets.dictionary)
        except VisionError as e:
            raise VisionError(f"{path}: dictionary: {e}") from None
        return bracelets

    @classmethod
    def from_subject(cls, subject, dictionary: str = "DICT_4X4_50") -> BraceletMap:
        """From :meth:`gaitsam.subject.Subject.marker_id_map` and each unit's ``marker_size``."""
        markers = subject.marker_id_map()
        sizes = {mid: float(subject.units[unit].marker_size) for mid, (unit, _) in markers.items()}
        default = next(iter(sizes.values()), MARKER_SIZE_M)
        return cls(markers, dictionary, default, {k: v for k, v in sizes.items() if v != default})

    def detector(self, camera: Camera, **kwargs) -> MarkerDetector:
        """A :class:`MarkerDetector` reporting only the bracelets' ids."""
        return MarkerDetector(
            camera,
            self.dictionary,
            self.marker_size,
            marker_sizes=self.marker_sizes,
            ids=set(self.markers),
            **kwargs,
        )
