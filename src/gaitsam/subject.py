"""`Subject`: the person's skeleton and where each VIMU sits on it.

A `Subject` holds everything `LowerLimbModel` needs to build the 18-DoF model:
joint-centre geometry (the outcome of anatomical calibration, paper Sec. II.B.2)
and, per VIMU, its pose on its segment and the unit's own rigid geometry
(bracelet markers and IMU, paper Fig. 3 and Eq. 2).

Segment frames follow OpenSim Gait2392 in the standing posture: X forward, Y up,
Z right.  The pelvis origin is the mid-ASIS point, femur and tibia origins sit at
the hip and knee centres, and the foot origin at the ankle centre (the universal
ankle's two axes meet there).

Marker frames follow OpenCV's ArUco convention (Z out of the face).  A unit's frame
is its central marker's frame.

File format (TOML, SI units, quaternions w, x, y, z)::

    name = "S01"
    [skeleton]
    hip_centre_r = [-0.0707, -0.0661, 0.0835]     # in the pelvis frame
    hip_centre_l = [-0.0707, -0.0661, -0.0835]
    femur_length_r = 0.40   # hip centre to knee centre
    ...
    [units.sacrum]
    segment = "pelvis"
    segment_T_unit = { position = [...], quaternion = [...] }
    unit_T_imu = { ... }
    unit_T_left = { ... }
    unit_T_right = { ... }
    marker_size = 0.036
    marker_ids = { central = 0, left = 1, right = 2 }
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from gaitsam.conventions import (
    MARKER_ROLES,
    MARKER_SIZE_M,
    SEGMENT_NAMES,
    UNIT_NAMES,
    UNIT_SEGMENT,
    pose_from_position_quat,
    pose_to_position_quat,
)
from gaitsam.io.atomic import atomic_write_text
from gaitsam.io.files import InputFileError, read_text


class SubjectError(ValueError):
    """A subject file or value that cannot describe a skeleton; the message says what to fix."""


def _rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def _pose(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


# A marker facing backwards (towards the cameras behind the treadmill): its Z points
# along −X of the segment, its Y up and its X to the segment's right (+Z).
_FACING_BACKWARDS = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]).T
# columns are the marker axes (x_m, y_m, z_m) in segment coordinates: x_m=+Z, y_m=+Y, z_m=−X


def default_bracelet(
    *, side_offset: float = 0.045, side_angle_deg: float = 40.0, side_depth: float = 0.012
) -> tuple[np.ndarray, np.ndarray]:
    """Side-marker poses in the central marker frame of a 3D-printed bracelet.

    The left and right markers sit ``side_offset`` to either side of the central one,
    set back by ``side_depth`` and turned outwards by ``side_angle_deg`` about the
    marker's Y axis, so that at least one marker faces a camera over a wider range of
    heading (paper Fig. 3).  Returns ``(unit_T_left, unit_T_right)``.

    With 3.6 cm markers, 4.5 cm puts the edges about 13 mm apart (3.5 cm left 3 mm, so
    a printed white margin of one marker covered its neighbour's black border).
    """
    unit_T_left = _pose(_rot("y", -side_angle_deg), [-side_offset, 0.0, -side_depth])
    unit_T_right = _pose(_rot("y", side_angle_deg), [side_offset, 0.0, -side_depth])
    return unit_T_left, unit_T_right


def default_unit_T_imu() -> np.ndarray:
    """IMU pose in the central marker frame: the chip 1 cm behind the marker, its axes
    turned 90° about the marker normal (as a typical MPU-6050 breakout is mounted)."""
    return _pose(_rot("z", 90.0), [0.0, 0.0, -0.010])


@dataclass
class UnitPlacement:
    """One VIMU: its pose on its segment and its internal rigid geometry.

    Attributes
    ----------
    segment : str
        Segment the unit is strapped to (``pelvis``, ``foot_r``, ``foot_l``).
    segment_T_unit : (4, 4) array
        Central marker frame in the segment frame (sensor-to-segment calibration).
    unit_T_imu : (4, 4) array
        IMU frame in the central marker frame (IMU-to-marker calibration).
    unit_T_left, unit_T_right : (4, 4) arrays
        Side markers in the central marker frame (bracelet calibration, Eq. 2).
    marker_size : float
        Printed marker side (m).
    marker_ids : dict
        ArUco id of each role (``central``, ``left``, ``right``).
    """

    segment: str
    segment_T_unit: np.ndarray
    unit_T_imu: np.ndarray = field(default_factory=default_unit_T_imu)
    unit_T_left: np.ndarray = field(default_factory=lambda: default_bracelet()[0])
    unit_T_right: np.ndarray = field(default_factory=lambda: default_bracelet()[1])
    marker_size: float = MARKER_SIZE_M
    marker_ids: dict[str, int] = field(default_factory=dict)

    def unit_T_marker(self, role: str) -> np.ndarray:
        """Pose of the marker with ``role`` in the unit (central marker) frame."""
        if role == "central":
            return np.eye(4)
        if role == "left":
            return self.unit_T_left
        if role == "right":
            return self.unit_T_right
        raise SubjectError(f"unknown marker role {role!r}; expected one of {MARKER_ROLES}")


@dataclass
class Subject:
    """Skeleton geometry and VIMU placement of one person.

    Attributes
    ----------
    name : str
    hip_centre_r, hip_centre_l : (3,) arrays
        Hip joint centres in the pelvis frame (m), e.g. from Bell et al. 1989.
    femur_length_r, femur_length_l : float
        Hip-centre to knee-centre distance (m).
    tibia_length_r, tibia_length_l : float
        Knee-centre to ankle-centre distance (m).
    heel_point_r, heel_point_l : (3,) arrays
        Posterior heel (calcaneus) point in the foot frame (m): where gait events and
        stride lengths are measured.
    toe_point_r, toe_point_l : (3,) arrays
        Toe (2nd metatarsal head) point in the foot frame (m): foot progression.
    units : dict[str, UnitPlacement]
        One entry per VIMU name in :data:`gaitsam.conventions.UNIT_NAMES`.
    height, mass : float
        Optional anthropometrics (m, kg); used for segment inertias only.
    calibration_uncertainty : dict or None
        The calibration's uncertainty as ``gaitsam calibrate subject`` recorded it (the
        file's ``[calibration.uncertainty]``; :mod:`gaitsam.calibration.uncertainty`), or None.
    """

    name: str = "default"
    hip_centre_r: np.ndarray = field(default_factory=lambda: np.array([-0.0707, -0.0661, 0.0835]))
    hip_centre_l: np.ndarray = field(default_factory=lambda: np.array([-0.0707, -0.0661, -0.0835]))
    femur_length_r: float = 0.405
    femur_length_l: float = 0.405
    tibia_length_r: float = 0.415
    tibia_length_l: float = 0.415
    heel_point_r: np.ndarray = field(default_factory=lambda: np.array([-0.055, -0.055, 0.005]))
    heel_point_l: np.ndarray = field(default_factory=lambda: np.array([-0.055, -0.055, -0.005]))
    toe_point_r: np.ndarray = field(default_factory=lambda: np.array([0.150, -0.065, 0.010]))
    toe_point_l: np.ndarray = field(default_factory=lambda: np.array([0.150, -0.065, -0.010]))
    units: dict[str, UnitPlacement] = field(default_factory=lambda: default_units())
    height: float = 1.75
    mass: float = 72.0
    calibration_uncertainty: dict | None = None

    def __post_init__(self) -> None:
        self._coerce()
        self.validate()

    def _coerce(self) -> None:
        for attr in (
            "hip_centre_r",
            "hip_centre_l",
            "heel_point_r",
            "heel_point_l",
            "toe_point_r",
            "toe_point_l",
        ):
            setattr(self, attr, np.asarray(getattr(self, attr), dtype=float).reshape(3))

    # ------------------------------------------------------------------ checks
    def validate(self, source: str = "subject") -> None:
        """Raise :class:`SubjectError` naming the field when the geometry is implausible."""
        for attr in ("femur_length_r", "femur_length_l", "tibia_length_r", "tibia_length_l"):
            value = float(getattr(self, attr))
            if not 0.15 <= value <= 0.7:
                raise SubjectError(
                    f"{source}: {attr} = {value!r} m is not a plausible adult segment length "
                    "(0.15–0.7 m); lengths are in metres"
                )
        if self.hip_centre_r[2] <= 0 or self.hip_centre_l[2] >= 0:
            raise SubjectError(
                f"{source}: hip_centre_r must have z > 0 and hip_centre_l z < 0 (Z points right); "
                "left and right look swapped"
            )
        missing = [u for u in UNIT_NAMES if u not in self.units]
        if missing:
            raise SubjectError(f"{source}: [units] lacks {missing}; every subject needs {list(UNIT_NAMES)}")
        for name, unit in self.units.items():
            if unit.segment not in SEGMENT_NAMES:
                raise SubjectError(f"{source}: units.{name}.segment = {unit.segment!r} is not one of {SEGMENT_NAMES}")
            for attr in ("segment_T_unit", "unit_T_imu", "unit_T_left", "unit_T_right"):
                T = np.asarray(getattr(unit, attr), dtype=float)
                if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
                    raise SubjectError(f"{source}: units.{name}.{attr} is not a rigid 4×4 transform")
                setattr(unit, attr, T)

    def femur_length(self, side: str) -> float:
        return float(getattr(self, f"femur_length_{side}"))

    def tibia_length(self, side: str) -> float:
        return float(getattr(self, f"tibia_length_{side}"))

    def hip_centre(self, side: str) -> np.ndarray:
        return getattr(self, f"hip_centre_{side}")

    def heel_point(self, side: str) -> np.ndarray:
        return getattr(self, f"heel_point_{side}")

    def toe_point(self, side: str) -> np.ndarray:
        return getattr(self, f"toe_point_{side}")

    def marker_id_map(self) -> dict[int, tuple[str, str]]:
        """ArUco id → (unit, role) for every marker of every unit."""
        out: dict[int, tuple[str, str]] = {}
        for unit_name, unit in self.units.items():
            for role, marker_id in unit.marker_ids.items():
                out[int(marker_id)] = (unit_name, role)
        return out

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        def pose(T: np.ndarray) -> dict:
            p, q = pose_to_position_quat(T)
            return {"position": p.tolist(), "quaternion": q.tolist()}

        doc = {
            "name": self.name,
            "height": float(self.height),
            "mass": float(self.mass),
            "skeleton": {
                "hip_centre_r": self.hip_centre_r.tolist(),
                "hip_centre_l": self.hip_centre_l.tolist(),
                "femur_length_r": float(self.femur_length_r),
                "femur_length_l": float(self.femur_length_l),
                "tibia_length_r": float(self.tibia_length_r),
                "tibia_length_l": float(self.tibia_length_l),
                "heel_point_r": self.heel_point_r.tolist(),
                "heel_point_l": self.heel_point_l.tolist(),
                "toe_point_r": self.toe_point_r.tolist(),
                "toe_point_l": self.toe_point_l.tolist(),
            },
            "units": {
                name: {
                    "segment": u.segment,
                    "segment_T_unit": pose(u.segment_T_unit),
                    "unit_T_imu": pose(u.unit_T_imu),
                    "unit_T_left": pose(u.unit_T_left),
                    "unit_T_right": pose(u.unit_T_right),
                    "marker_size": float(u.marker_size),
                    "marker_ids": {k: int(v) for k, v in u.marker_ids.items()},
                }
                for name, u in self.units.items()
            },
        }
        if self.calibration_uncertainty:
            doc["calibration"] = {"uncertainty": self.calibration_uncertainty}
        return doc

    @classmethod
    def from_dict(cls, d: dict, source: str = "subject") -> Subject:
        def need(table: dict, key: str, where: str):
            if key not in table:
                raise SubjectError(
                    f"{source}: missing field {where}{key}; see the Subject file format in gaitsam.subject"
                )
            return table[key]

        def pose(table: dict, where: str) -> np.ndarray:
            p = np.asarray(need(table, "position", where), dtype=float)
            q = np.asarray(need(table, "quaternion", where), dtype=float)
            if p.shape != (3,) or q.shape != (4,):
                raise SubjectError(f"{source}: {where} needs position [x, y, z] and quaternion [w, x, y, z]")
            norm = np.linalg.norm(q)
            if not 0.9 < norm < 1.1:
                raise SubjectError(
                    f"{source}: {where}quaternion has norm {norm:.3f}; give a unit quaternion (w, x, y, z)"
                )
            return pose_from_position_quat(p, q / norm)

        skel = need(d, "skeleton", "")
        units = {}
        for name, u in need(d, "units", "").items():
            where = f"units.{name}."
            units[name] = UnitPlacement(
                segment=need(u, "segment", where),
                segment_T_unit=pose(need(u, "segment_T_unit", where), where + "segment_T_unit."),
                unit_T_imu=pose(need(u, "unit_T_imu", where), where + "unit_T_imu."),
                unit_T_left=pose(need(u, "unit_T_left", where), where + "unit_T_left."),
                unit_T_right=pose(need(u, "unit_T_right", where), where + "unit_T_right."),
                marker_size=float(u.get("marker_size", MARKER_SIZE_M)),
                marker_ids={k: int(v) for k, v in u.get("marker_ids", {}).items()},
            )
        kwargs = {
            k: need(skel, k, "skeleton.")
            for k in (
                "hip_centre_r",
                "hip_centre_l",
                "femur_length_r",
                "femur_length_l",
                "tibia_length_r",
                "tibia_length_l",
            )
        }
        for k in ("heel_point_r", "heel_point_l", "toe_point_r", "toe_point_l"):
            if k in skel:
                kwargs[k] = skel[k]
        subject = cls.__new__(cls)
        defaults = cls()
        subject.__dict__.update(defaults.__dict__)
        subject.name = str(d.get("name", "unnamed"))
        subject.height = float(d.get("height", defaults.height))
        subject.mass = float(d.get("mass", defaults.mass))
        for k, v in kwargs.items():
            setattr(subject, k, np.asarray(v, dtype=float) if isinstance(v, list) else float(v))
        subject.units = units
        calibration = d.get("calibration", {})
        subject.calibration_uncertainty = calibration.get("uncertainty") if isinstance(calibration, dict) else None
        subject._coerce()
        subject.validate(source)
        return subject

    def save(self, path: str | Path) -> Path:
        """Write the subject as TOML, atomically."""
        return atomic_write_text(path, tomli_w.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> Subject:
        """Read a subject TOML; errors name the file and the field."""
        path = Path(path)
        try:
            d = tomllib.loads(read_text(path, what="subject file"))
        except FileNotFoundError:
            raise SubjectError(f"{path}: subject file not found") from None
        except InputFileError as e:
            raise SubjectError(str(e)) from None
        except tomllib.TOMLDecodeError as e:
            raise SubjectError(f"{path}: not valid TOML ({e})") from None
        try:
            return cls.from_dict(d, source=str(path))
        except SubjectError:
            raise
        except (AttributeError, TypeError, ValueError, KeyError, OverflowError) as e:  # a table for a number, 1e400...
            raise SubjectError(
                f"{path}: a field has the wrong type ({type(e).__name__}: {e}); see the Subject file format in "
                "gaitsam.subject (numbers in metres, [x, y, z] lists, one [units.NAME] table per unit)"
            ) from None


def default_units() -> dict[str, UnitPlacement]:
    """VIMU placement of the paper: one unit on the sacrum, one on each heel, all
    facing the cameras behind the treadmill, with ArUco ids 0–8 (3 per unit)."""
    # Sacrum: on the mid-PSIS, 17 cm behind the mid-ASIS origin, marker facing back.
    sacrum = UnitPlacement(
        segment="pelvis",
        segment_T_unit=_pose(_FACING_BACKWARDS, [-0.175, 0.005, 0.0]),
        marker_ids={"central": 0, "left": 1, "right": 2},
    )
    units = {UNIT_NAMES[0]: sacrum}
    # Heels: on the posterior calcaneus, facing back and tilted 15° upwards.
    for k, side in enumerate(("r", "l")):
        sign = 1.0 if side == "r" else -1.0
        R = _FACING_BACKWARDS @ _rot("x", -15.0)
        units[f"heel_{side}"] = UnitPlacement(
            segment=UNIT_SEGMENT[f"heel_{side}"],
            segment_T_unit=_pose(R, [-0.085, -0.035, 0.004 * sign]),
            marker_ids={"central": 3 + 3 * k, "left": 4 + 3 * k, "right": 5 + 3 * k},
        )
    return units
