"""OpenSim ``.mot`` / ``.sto`` motion files.

The layout OpenSim's ``Storage`` reads and writes::

    Coordinates              <- a name line
    version=1
    nRows=211
    nColumns=24              <- counts the time column
    inDegrees=yes
    <free text lines>
    endheader
    time<TAB>pelvis_tilt<TAB>...
    0.5<TAB>4.76<TAB>...

Columns are matched by name, never by position.  With ``inDegrees=yes`` the
angular coordinates are in degrees while translations stay in metres (OpenSim's
convention).  gaitsam keeps OpenSim's coordinate signs inside the program, so
reading and writing coordinates changes units only.

With the ``opensim`` extra (``pip install gaitsam[opensim]``), :func:`write_osim`
exports a subject's model as ``.osim`` with Gait2392's body, joint and coordinate
names, and :func:`check_mot_loads` poses an OpenSim model with a ``.mot``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam.conventions import (
    COORDINATE_NAMES,
    MARKER_ROLES,
    N_DOF,
    coordinates_from_degrees,
    coordinates_to_degrees,
)
from gaitsam.io.atomic import atomic_write_text
from gaitsam.io.files import InputFileError, read_text

logger = logging.getLogger(__name__)


class MotFileError(ValueError):
    """A ``.mot``/``.sto`` file that cannot be read; the message names the file and line."""


@dataclass
class MotionTable:
    """The content of a ``.mot``/``.sto`` file.

    Attributes
    ----------
    time : (N,) array
        The ``time`` column (s).
    columns : list of str
        The other column names, in file order.
    data : (N, M) array
        The values of ``columns``, as printed (degrees when ``in_degrees``).
    in_degrees : bool
        The header's ``inDegrees`` flag.
    header : dict
        ``name`` (the first line), every ``key=value`` line (values as text) and
        ``comments`` (the other header lines).
    """

    time: np.ndarray
    columns: list[str]
    data: np.ndarray
    in_degrees: bool
    header: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        """The values of column ``name`` (``KeyError`` naming the available ones)."""
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise KeyError(f"no column {name!r}; columns are {self.columns}") from None


def read_mot(path: str | Path) -> MotionTable:
    """Read an OpenSim ``.mot``/``.sto`` file.

    Raises :class:`MotFileError` naming the file and line for a missing
    ``endheader``, a header count (``nRows``/``nColumns``) that disagrees with the
    table, a row with the wrong number of values or a non-number, and times that
    do not increase.
    """
    path = Path(path)
    try:
        text = read_text(path, what="motion file", encoding="utf-8-sig")
    except FileNotFoundError:
        raise MotFileError(f"{path}: file not found") from None
    except InputFileError as e:
        raise MotFileError(str(e)) from None
    lines = text.splitlines()
    try:
        end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    except StopIteration:
        raise MotFileError(
            f"{path}: no 'endheader' line; an OpenSim motion file has a header ending with 'endheader'"
        ) from None

    header: dict = {"comments": []}
    for i, raw in enumerate(lines[:end]):
        line = raw.strip()
        if "=" in line:
            key, value = line.split("=", 1)
            header[key.strip()] = value.strip()
        elif i == 0:
            header["name"] = line
        elif line:
            header["comments"].append(line)

    label_index = end + 1
    while label_index < len(lines) and not lines[label_index].strip():
        label_index += 1
    if label_index >= len(lines):
        raise MotFileError(f"{path}: line {end + 2}: no column labels after 'endheader'")
    labels = _split(lines[label_index])
    if not labels or labels[0].lower() != "time":
        raise MotFileError(f"{path}: line {label_index + 1}: the first column must be 'time', found {labels[:1]}")
    duplicated = sorted({c for c in labels if labels.count(c) > 1})
    if duplicated:
        raise MotFileError(f"{path}: line {label_index + 1}: duplicated column names {duplicated}")

    rows: list[list[float]] = []
    row_lines: list[int] = []
    for k in range(label_index + 1, len(lines)):
        line = lines[k]
        if not line.strip():
            continue
        fields = _split(line)
        if len(fields) != len(labels):
            raise MotFileError(
                f"{path}: line {k + 1}: {len(fields)} values for {len(labels)} columns; "
                "every row needs one value per column label"
            )
        try:
            rows.append([float(v) for v in fields])
        except ValueError as e:
            raise MotFileError(f"{path}: line {k + 1}: not a number ({e})") from None
        row_lines.append(k + 1)
    if not rows:
        raise MotFileError(f"{path}: line {label_index + 2}: the table has no rows")
    table = np.asarray(rows, dtype=float)

    _check_count(path, header, "nRows", len(rows), lines)
    _check_count(path, header, "nColumns", len(labels), lines)
    time = table[:, 0]
    bad_time = np.flatnonzero(~np.isfinite(time))
    if bad_time.size:
        raise MotFileError(
            f"{path}: line {row_lines[bad_time[0]]}: time is {time[bad_time[0]]}; give a number of seconds"
        )
    not_increasing = np.flatnonzero(np.diff(time) <= 0.0)
    if not_increasing.size:
        k = not_increasing[0] + 1
        raise MotFileError(
            f"{path}: line {row_lines[k]}: time {float(time[k])!r} does not increase from the previous row "
            f"({float(time[k - 1])!r}); times must be strictly increasing"
        )
    in_degrees = str(header.get("inDegrees", "no")).strip().lower() in ("yes", "true", "1")
    return MotionTable(time=time, columns=labels[1:], data=table[:, 1:], in_degrees=in_degrees, header=header)


def _split(line: str) -> list[str]:
    # OpenSim writes tabs; hand-edited files often use spaces.
    return line.strip().split("\t") if "\t" in line else line.split()


def _check_count(path: Path, header: dict, key: str, actual: int, lines: list[str]) -> None:
    if key not in header:
        return
    line_no = next(i + 1 for i, line in enumerate(lines) if line.strip().startswith(key))
    try:
        declared = int(header[key])
    except ValueError:
        raise MotFileError(f"{path}: line {line_no}: {key}={header[key]!r} is not a whole number") from None
    if declared != actual:
        raise MotFileError(
            f"{path}: line {line_no}: {key}={declared} but the table has {actual}; fix the header to {key}={actual}"
        )


def write_mot(
    path: str | Path,
    time: np.ndarray,
    columns: Sequence[str],
    data: np.ndarray,
    in_degrees: bool = True,
    name: str = "gaitsam",
    *,
    digits: int = 12,
) -> Path:
    """Write an OpenSim ``.mot``/``.sto`` file atomically.

    Parameters
    ----------
    time : (N,) array
        Strictly increasing times (s).
    columns : sequence of str
        Column names (without ``time``).
    data : (N, M) array
        Values, already in the units the ``inDegrees`` flag announces.
    in_degrees : bool
        Written as ``inDegrees=yes|no``; no conversion happens here.
    name : str
        The header's first line.
    digits : int
        Significant digits printed (``%.{digits}g``); 17 reads back bit-identical.
    """
    time = np.asarray(time, dtype=float).reshape(-1)
    data = np.asarray(data, dtype=float)
    columns = list(columns)
    if data.ndim != 2 or data.shape != (time.size, len(columns)):
        raise ValueError(f"{path}: data has shape {data.shape}, expected ({time.size}, {len(columns)})")
    if any(not c or "\t" in c or " " in c for c in columns) or "time" in columns:
        raise ValueError(f"{path}: column names must be non-empty words without spaces, tabs or 'time'")
    if time.size and np.any(np.diff(time) <= 0):
        raise ValueError(f"{path}: time must be strictly increasing")
    fmt = f"%.{digits}g"
    out = [
        name.strip() or "gaitsam",
        "version=1",
        f"nRows={time.size}",
        f"nColumns={len(columns) + 1}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
        "endheader",
        "\t".join(["time", *columns]),
    ]
    table = np.column_stack([time, data]) if time.size else np.zeros((0, len(columns) + 1))
    out.extend("\t".join(fmt % v for v in row) for row in table.tolist())
    return atomic_write_text(path, "\n".join(out) + "\n")


def read_coordinates(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read the 18 gaitsam coordinates from a ``.mot`` file.

    Returns
    -------
    t : (N,) array
        Time (s).
    q : (N, 18) array
        Coordinates in gaitsam order (:data:`~gaitsam.conventions.COORDINATE_NAMES`),
        SI (rad, m), OpenSim signs.  Angular columns are converted from degrees when
        the file says ``inDegrees=yes``; pelvis translations stay in metres.
        A coordinate absent from the file is NaN.  OpenSim 4 state columns
        (``/jointset/<joint>/<coordinate>/value``) are recognised; speeds are not read.
    missing : list of str
        The coordinates absent from the file.

    Columns the model does not have (``mtp_angle_r``, ``lumbar_*``...) are ignored
    and reported in the log at INFO level.
    """
    table = read_mot(path)
    q = np.full((table.time.size, N_DOF), np.nan)
    missing: list[str] = []
    used: set[str] = set()
    for i, coordinate in enumerate(COORDINATE_NAMES):
        column = _coordinate_column(table.columns, coordinate)
        if column is None:
            missing.append(coordinate)
            continue
        q[:, i] = table.column(column)
        used.add(column)
        bad = np.flatnonzero(~np.isfinite(q[:, i]))
        if bad.size:  # a gap in a coordinate is not a coordinate: nothing downstream can use it
            raise MotFileError(
                f"{path}: {column} is {q[bad[0], i]} at time {table.time[bad[0]]!r} ({bad.size} row(s)); "
                "fill the gap (interpolate) or cut the trial there"
            )
    if table.in_degrees:
        q = coordinates_from_degrees(q)
    ignored = [c for c in table.columns if c not in used]
    if ignored:
        logger.info("%s: ignored columns not in the 18-DoF model: %s", path, ", ".join(ignored))
    if missing:
        logger.info("%s: coordinates absent from the file (NaN): %s", path, ", ".join(missing))
    return table.time.copy(), q, missing


def _coordinate_column(columns: list[str], coordinate: str) -> str | None:
    """The column holding ``coordinate``: its plain name (``.mot``) or, in OpenSim 4 state
    files, a path ending in ``/<coordinate>/value`` (e.g. ``/jointset/hip_r/hip_flexion_r/value``)."""
    if coordinate in columns:
        return coordinate
    matches = [c for c in columns if c.endswith(f"/{coordinate}/value")]
    return matches[0] if len(matches) == 1 else None


def write_coordinates(path: str | Path, t: np.ndarray, q: np.ndarray, *, name: str = "Coordinates") -> Path:
    """Write ``q`` (N, 18) in gaitsam order and SI as an OpenSim ``.mot`` with
    ``inDegrees=yes`` (angles in degrees, translations in metres, OpenSim signs)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != N_DOF:
        raise ValueError(f"{path}: q has shape {q.shape}, expected (N, {N_DOF}) in gaitsam order")
    return write_mot(path, t, COORDINATE_NAMES, coordinates_to_degrees(q), in_degrees=True, name=name)


# =========================================================================== .osim export
GAIT2392_RANGES_DEG: dict[str, tuple[float, float]] = {
    "pelvis_tilt": (-90.0, 90.0),
    "pelvis_list": (-90.0, 90.0),
    "pelvis_rotation": (-90.0, 90.0),
    "hip_flexion": (-120.0, 120.0),
    "hip_adduction": (-120.0, 120.0),
    "hip_rotation": (-120.0, 120.0),
    "knee_angle": (-120.0, 10.0),
    "ankle_angle": (-90.0, 90.0),
    "subtalar_angle": (-90.0, 90.0),
}
"""Coordinate ranges of Gait2392 (degrees); the pelvis translations take (−5, 5), (−1, 2), (−3, 3) m."""
GAIT2392_TRANSLATION_RANGES_M = {"pelvis_tx": (-5.0, 5.0), "pelvis_ty": (-1.0, 2.0), "pelvis_tz": (-3.0, 3.0)}

OSIM_BODY = {"pelvis": "pelvis", "femur": "femur", "tibia": "tibia", "foot": "calcn"}
"""gaitsam segment → Gait2392 body (``foot_r`` is ``calcn_r``; ``talus_r`` sits between ankle and subtalar)."""


class OpenSimUnavailable(ImportError):
    """OpenSim's Python package is not installed; the message says how to get it."""


def import_opensim():
    """The ``opensim`` module, or :class:`OpenSimUnavailable` with the install command."""
    try:
        import opensim
    except ImportError as e:
        raise OpenSimUnavailable(
            f"OpenSim is not installed ({e}); install the extra with `pip install gaitsam[opensim]` (opensim 4.6)"
        ) from None
    opensim.Logger.setLevelString("error")  # its info lines and missing-mesh warnings are not ours to print
    return opensim


def osim_body_name(segment: str) -> str:
    """Gait2392 body name of a gaitsam segment (``foot_l`` → ``calcn_l``)."""
    kind, _, side = segment.partition("_")
    return OSIM_BODY[kind] + (f"_{side}" if side else "")


def marker_name(unit: str, role: str) -> str:
    """The OpenSim marker of one bracelet marker: ``heel_r_central``, ``sacrum_left``..."""
    return f"{unit}_{role}"


def unit_frame_name(unit: str) -> str:
    """The OpenSim frame of a unit (its central marker's frame): ``heel_r_frame``."""
    return f"{unit}_frame"


def _transform(osim, T: np.ndarray):
    R = osim.Rotation()
    for i in range(3):
        for j in range(3):
            R.set(i, j, float(T[i, j]))
    return osim.Transform(R, osim.Vec3(*(float(x) for x in T[:3, 3])))


def _range(coordinate: str) -> tuple[float, float]:
    if coordinate in GAIT2392_TRANSLATION_RANGES_M:
        return GAIT2392_TRANSLATION_RANGES_M[coordinate]
    base = coordinate[:-2] if coordinate.endswith(("_r", "_l")) else coordinate
    lo, hi = GAIT2392_RANGES_DEG[base]
    return float(np.deg2rad(lo)), float(np.deg2rad(hi))


def build_osim_model(
    subject, *, markers: bool = True, landmarks: bool = True, unit_frames: bool = False, geometry: bool = True
):
    """The subject's model as an OpenSim ``Model`` with Gait2392's names and sequences.

    - ``ground_pelvis``: CustomJoint, rotations pelvis_tilt (Z), pelvis_list (X),
      pelvis_rotation (Y) in that body-fixed order, then translations pelvis_tx/ty/tz
      along ground X, Y, Z.
    - ``hip_r``/``hip_l``: CustomJoint at the hip centre, hip_flexion (Z), hip_adduction
      (X; −X on the left), hip_rotation (Y; −Y on the left).
    - ``knee_r``/``knee_l``: CustomJoint, knee_angle about Z at the femur length (the
      paper's hinge: no Gait2392 knee translation splines).
    - ``ankle_r``/``ankle_l`` (tibia → talus) and ``subtalar_r``/``subtalar_l`` (talus →
      calcn): ankle_angle about the tibia's Z and subtalar_angle about X (−X on the left),
      both through the ankle centre: the paper's universal ankle, whose axes are not
      Gait2392's oblique ones.  Coordinate names, signs and units are Gait2392's, so every
      ``.mot`` gaitsam writes loads on this model and on a scaled Gait2392.
    - one marker per bracelet marker (:func:`marker_name`) and per landmark (heel, toe,
      joint centres), and the shapes of :func:`gaitsam.model.segment_visuals`;
    - with ``unit_frames``, a frame ``<unit>_frame`` per unit (its central marker's frame,
      where the calibration puts it), for orientation targets.
    """
    osim = import_opensim()
    from gaitsam.model import LowerLimbModel

    lm = LowerLimbModel(subject)
    model = osim.Model()
    model.setName(f"gaitsam_{subject.name}")
    model.set_gravity(osim.Vec3(0.0, -9.81, 0.0))
    bodies = {}

    def vec(x) -> Any:
        return osim.Vec3(*(float(v) for v in x))

    def add_body(name: str, jid_segment: str | None, mass: float | None = None):
        if jid_segment is not None:
            inertia = lm.model.inertias[lm.model.frames[lm.frame_id(jid_segment)].parentJoint]
            mass_, com, I = inertia.mass, inertia.lever, inertia.inertia
        else:
            mass_, com, I = mass, np.zeros(3), np.eye(3) * 1e-4
        body = osim.Body(name, float(mass_), vec(com), osim.Inertia(*(float(I[i, i]) for i in range(3)), 0.0, 0.0, 0.0))
        model.addBody(body)
        bodies[name] = body
        return body

    def transform_axis(st, index: int, coordinate: str | None, axis) -> None:
        ax = st.updTransformAxis(index)
        if coordinate is not None:
            names = osim.ArrayStr()
            names.append(coordinate)
            ax.setCoordinateNames(names)
            ax.set_function(osim.LinearFunction(1.0, 0.0))
        else:
            ax.set_function(osim.Constant(0.0))
        ax.setAxis(vec(axis))

    def custom_joint(
        name, parent, location, child, rotations, translations=((None, (1, 0, 0)), (None, (0, 1, 0)), (None, (0, 0, 1)))
    ):
        st = osim.SpatialTransform()
        for k, (coordinate, axis) in enumerate(rotations):
            transform_axis(st, k, coordinate, axis)
        for k, (coordinate, axis) in enumerate(translations):
            transform_axis(st, 3 + k, coordinate, axis)
        joint = osim.CustomJoint(name, parent, vec(location), osim.Vec3(0), child, osim.Vec3(0), osim.Vec3(0), st)
        model.addJoint(joint)
        for k in range(joint.numCoordinates()):
            c = joint.upd_coordinates(k)
            lo, hi = _range(c.getName())
            c.setRangeMin(lo)
            c.setRangeMax(hi)
        return joint

    pelvis = add_body("pelvis", "pelvis")
    custom_joint(
        "ground_pelvis",
        model.getGround(),
        np.zeros(3),
        pelvis,
        (("pelvis_tilt", (0, 0, 1)), ("pelvis_list", (1, 0, 0)), ("pelvis_rotation", (0, 1, 0))),
        (("pelvis_tx", (1, 0, 0)), ("pelvis_ty", (0, 1, 0)), ("pelvis_tz", (0, 0, 1))),
    )
    for side in ("r", "l"):
        m = 1.0 if side == "r" else -1.0
        femur = add_body(f"femur_{side}", f"femur_{side}")
        custom_joint(
            f"hip_{side}",
            pelvis,
            subject.hip_centre(side),
            femur,
            (
                (f"hip_flexion_{side}", (0, 0, 1)),
                (f"hip_adduction_{side}", (m, 0, 0)),
                (f"hip_rotation_{side}", (0, m, 0)),
            ),
        )
        tibia = add_body(f"tibia_{side}", f"tibia_{side}")
        custom_joint(
            f"knee_{side}",
            femur,
            (0.0, -subject.femur_length(side), 0.0),
            tibia,
            ((f"knee_angle_{side}", (0, 0, 1)), (None, (0, 1, 0)), (None, (1, 0, 0))),
        )
        talus = add_body(f"talus_{side}", None, mass=0.1)
        custom_joint(
            f"ankle_{side}",
            tibia,
            (0.0, -subject.tibia_length(side), 0.0),
            talus,
            ((f"ankle_angle_{side}", (0, 0, 1)), (None, (1, 0, 0)), (None, (0, 1, 0))),
        )
        calcn = add_body(f"calcn_{side}", f"foot_{side}")
        custom_joint(
            f"subtalar_{side}",
            talus,
            np.zeros(3),
            calcn,
            ((f"subtalar_angle_{side}", (m, 0, 0)), (None, (0, 1, 0)), (None, (0, 0, 1))),
        )

    def body_of(frame: str):
        segment, placement = lm.segment_of_frame(frame)
        return bodies[osim_body_name(segment)], placement

    if markers:
        names = [(marker_name(u, r), lm.unit_frame(u, r)) for u in subject.units for r in MARKER_ROLES]
        if landmarks:
            names += [
                (n, n)
                for s in ("r", "l")
                for n in (f"hip_centre_{s}", f"knee_centre_{s}", f"ankle_centre_{s}", f"toe_{s}")
            ]
            names += [(f"heel_{s}", f"heel_{s}_point") for s in ("r", "l")]
        for name, frame in names:
            body, placement = body_of(frame)
            model.addMarker(osim.Marker(name, body, vec(placement[:3, 3])))
    if unit_frames:
        for unit in subject.units:
            body, placement = body_of(unit)
            body.addComponent(osim.PhysicalOffsetFrame(unit_frame_name(unit), body, _transform(osim, placement)))
    if geometry:
        for v in lm.visuals():
            body, placement = body_of(v.frame)
            T = placement @ v.frame_T_visual
            if v.shape == "cylinder":  # Simbody cylinders run along Y, URDF's along Z
                T = T @ np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])
            offset = osim.PhysicalOffsetFrame(f"{v.name}_frame", body, _transform(osim, T))
            body.addComponent(offset)
            if v.shape == "box":
                shape = osim.Brick(vec(np.asarray(v.size) / 2.0))
            elif v.shape == "cylinder":
                shape = osim.Cylinder(float(v.size[0]), float(v.size[1]) / 2.0)
            else:
                shape = osim.Sphere(float(v.size[0]))
            shape.setColor(vec(v.rgba[:3]))
            offset.attachGeometry(shape)
    model.finalizeConnections()
    return model


def write_osim(subject, path: str | Path) -> Path:
    """Write the subject's model as an OpenSim ``.osim`` file (atomically); see :func:`build_osim_model`."""
    import tempfile

    path = Path(path)
    model = build_osim_model(subject)
    model.initSystem()  # refuses an inconsistent model before anything is written
    with tempfile.TemporaryDirectory(prefix="gaitsam-osim-") as tmp:
        scratch = Path(tmp) / path.name
        model.printToXML(str(scratch))
        text = scratch.read_text(encoding="utf-8")
    return atomic_write_text(path, text)


def osim_forward_kinematics(model, q: np.ndarray, bodies: Sequence[str], state=None) -> dict[str, np.ndarray]:
    """World (ground) poses (4×4) of OpenSim bodies at gaitsam coordinates ``q`` (SI, gaitsam order).

    Coordinates are matched by name, so this works on gaitsam's ``.osim`` and on a scaled
    Gait2392 alike; ``model.initSystem()`` must have been called (its state may be passed).
    """
    if state is None:
        state = model.initSystem()
    coordinates = model.getCoordinateSet()
    for name, value in zip(COORDINATE_NAMES, np.asarray(q, dtype=float)):
        coordinates.get(name).setValue(state, float(value), False)
    model.realizePosition(state)
    out = {}
    for name in bodies:
        X = model.getBodySet().get(name).getTransformInGround(state)
        T = np.eye(4)
        R, p = X.R(), X.p()
        T[:3, :3] = [[R.get(i, j) for j in range(3)] for i in range(3)]
        T[:3, 3] = [p.get(i) for i in range(3)]
        out[name] = T
    return out


def check_mot_loads(model_path: str | Path, mot_path: str | Path) -> dict:
    """Load a ``.mot`` on an ``.osim`` model with OpenSim itself and pose the model at every row.

    Returns ``{"rows", "coordinates_matched", "unmatched_columns", "max_abs_deg"}``;
    raises ``ValueError`` naming the file when OpenSim cannot read it or a gaitsam
    coordinate has no column of the model.
    """
    osim = import_opensim()
    model = osim.Model(str(model_path))
    state = model.initSystem()
    table = osim.TimeSeriesTable(str(mot_path))
    labels = list(table.getColumnLabels())
    coordinates = model.getCoordinateSet()
    matched = [c for c in labels if coordinates.contains(c)]
    missing = [c for c in COORDINATE_NAMES if c not in labels]
    if missing:
        raise ValueError(f"{mot_path}: columns {missing} missing; every gaitsam .mot has the 18 coordinates")
    in_degrees = table.getTableMetaDataAsString("inDegrees").strip().lower() == "yes"
    values = table.getMatrix().to_numpy()
    columns = {c: labels.index(c) for c in matched}
    largest = 0.0
    for row in values:
        for c, k in columns.items():
            coordinate = coordinates.get(c)
            v = float(row[k])
            if in_degrees and coordinate.getMotionType() == osim.Coordinate.Rotational:
                largest = max(largest, abs(v))
                v = np.deg2rad(v)
            coordinate.setValue(state, v, False)
        model.realizePosition(state)
    return {
        "rows": int(values.shape[0]),
        "coordinates_matched": matched,
        "unmatched_columns": [c for c in labels if c not in columns],
        "max_abs_deg": largest,
    }
