"""Results to the motion-capture world: C3D (through ezc3d) and TRC.

What a gaitsam estimate becomes in a lab's tools (Mokka, Vicon Nexus, Visual3D,
OpenSim), all computed by forward kinematics of the estimated coordinates:

- virtual markers: the three markers of each unit (``sacrum_central`` …
  ``heel_l_right``) and Plug-in-Gait-named landmarks: ``SACR`` (the sacrum unit),
  ``RHEE``/``LHEE`` (heel points), ``RTOE``/``LTOE`` (toe points), ``RHJC``/``LHJC``,
  ``RKJC``/``LKJC``, ``RAJC``/``LAJC`` (joint centres), so that heel-strike detectors
  find what they look for (``gaitsam gait exported.c3d`` reads them back);
- segment markers, Plug-in-Gait style: for each segment its origin ``O`` and points
  100 mm along its anterior ``A`` (+X), lateral-left ``L`` (−Z) and proximal ``P``
  (+Y) axes: ``PELO PELA PELL PELP``, ``RFEO…`` (femur), ``RTIO…`` (tibia), ``RFOO…``
  (foot), ``L…`` on the left;
- joint angles as Plug-in-Gait-style points in ``POINT:ANGLES`` (degrees, clinical
  signs, the side's own mirrored view): ``?PelvisAngles`` (X anterior tilt, Y
  obliquity up, Z rotation forward), ``?HipAngles`` (X flexion, Y adduction, Z
  internal rotation), ``?KneeAngles`` (X flexion), ``?AnkleAngles`` (X dorsiflexion,
  Y inversion, from the subtalar coordinate), ``?FootProgressAngles`` (Z, internal
  +); components the model does not have are 0;
- the gait events (``Foot Strike`` / ``Foot Off``, context ``Left``/``Right``).

Positions stay in R0 (X forward, Y up, Z right: OpenSim's ground), in millimetres;
C3D files of other labs are often Z-up, and readers find the vertical from the data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.conventions import COORDINATE_INDEX, MARKER_ROLES, RAD2DEG, clinical_pelvis
from gaitsam.io.atomic import atomic_write_bytes

SEGMENT_CODES = {
    "pelvis": "PEL",
    "femur_r": "RFE",
    "tibia_r": "RTI",
    "foot_r": "RFO",
    "femur_l": "LFE",
    "tibia_l": "LTI",
    "foot_l": "LFO",
}
SEGMENT_AXIS_LENGTH_M = 0.1
LANDMARKS = {
    "SACR": "sacrum",
    "RHEE": "heel_r",
    "LHEE": "heel_l",
    "RTOE": "toe_r",
    "LTOE": "toe_l",
    "RHJC": "hip_centre_r",
    "LHJC": "hip_centre_l",
    "RKJC": "knee_centre_r",
    "LKJC": "knee_centre_l",
    "RAJC": "ankle_centre_r",
    "LAJC": "ankle_centre_l",
}
"""Plug-in-Gait-style landmark name → gaitsam model point."""
ANGLE_POINTS = ("PelvisAngles", "HipAngles", "KneeAngles", "AnkleAngles", "FootProgressAngles")


@dataclass
class VirtualMarkers:
    """Marker trajectories (m, R0) and Plug-in-Gait-style angles (deg) of a trajectory.

    Attributes
    ----------
    t : (N,) array
    markers : dict name → (N, 3)
    angles : dict name → (N, 3)
        ``LHipAngles``…, degrees, clinical signs.
    events : list of (label, side, time)
        ``("Foot Strike", "Left", 1.23)``.
    """

    t: np.ndarray
    markers: dict[str, np.ndarray]
    angles: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[tuple[str, str, float]] = field(default_factory=list)


def virtual_markers(trajectory, subject, events: dict | None = None) -> VirtualMarkers:
    """The markers, segment frames, angles and events of a trajectory (see the module)."""
    from gaitsam.gait.events import progression_directions
    from gaitsam.gait.variables import foot_progression_angle
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(subject)
    Q = trajectory.q
    markers: dict[str, np.ndarray] = {}
    for unit in subject.units:
        for role in MARKER_ROLES:
            markers[f"{unit}_{role}"] = model.frame_poses_batch(Q, model.unit_frame(unit, role))[:, :3, 3]
    for name, point in LANDMARKS.items():
        markers[name] = model.point_positions_batch(Q, point)
    for segment, code in SEGMENT_CODES.items():
        poses = model.frame_poses_batch(Q, segment)
        origin, R = poses[:, :3, 3], poses[:, :3, :3]
        markers[f"{code}O"] = origin
        markers[f"{code}A"] = origin + SEGMENT_AXIS_LENGTH_M * R[:, :, 0]
        markers[f"{code}L"] = origin - SEGMENT_AXIS_LENGTH_M * R[:, :, 2]
        markers[f"{code}P"] = origin + SEGMENT_AXIS_LENGTH_M * R[:, :, 1]

    angles: dict[str, np.ndarray] = {}
    deg = Q * RAD2DEG
    zeros = np.zeros(len(Q))
    directions, _ = progression_directions(trajectory.t, markers["SACR"], markers["RHEE"])
    for side, prefix in (("l", "L"), ("r", "R")):
        angles[f"{prefix}PelvisAngles"] = clinical_pelvis(deg, side)

        def col(name: str, side: str = side) -> np.ndarray:
            return deg[:, COORDINATE_INDEX[f"{name}_{side}"]]

        angles[f"{prefix}HipAngles"] = np.column_stack([col("hip_flexion"), col("hip_adduction"), col("hip_rotation")])
        angles[f"{prefix}KneeAngles"] = np.column_stack([-col("knee_angle"), zeros, zeros])
        angles[f"{prefix}AnkleAngles"] = np.column_stack([col("ankle_angle"), col("subtalar_angle"), zeros])
        fpa = foot_progression_angle(markers[f"{prefix}HEE"], markers[f"{prefix}TOE"], directions, side)
        angles[f"{prefix}FootProgressAngles"] = np.column_stack([zeros, zeros, fpa])

    out_events: list[tuple[str, str, float]] = []
    for kind, label in (("heel_strikes", "Foot Strike"), ("toe_offs", "Foot Off")):
        for side, times in ((events or {}).get(kind) or {}).items():
            out_events += [(label, "Right" if side == "r" else "Left", float(t)) for t in times]
    return VirtualMarkers(
        t=trajectory.t.copy(), markers=markers, angles=angles, events=sorted(out_events, key=lambda e: e[2])
    )


def resample(trajectory, rate_hz: float):
    """The trajectory's q on the regular grid ``t0 + k / rate_hz`` (linear interpolation per
    coordinate), for formats that store one rate (C3D, TRC).  Returns a new Trajectory."""
    from gaitsam.trajectory import Trajectory

    t = trajectory.t
    grid = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * rate_hz + 1e-9)) + 1) / rate_hz
    q = np.column_stack([np.interp(grid, t, trajectory.q[:, j]) for j in range(trajectory.q.shape[1])])
    return Trajectory(t=grid, q=q, method=trajectory.method)


def regular_rate(t: np.ndarray) -> float | None:
    """The sampling rate when the samples are evenly spaced (within 5 % of the median interval), else None."""
    dt = np.diff(t)
    if dt.size == 0:
        return None
    rate = 1.0 / float(np.median(dt))
    return rate if np.max(np.abs(dt * rate - 1.0)) <= 0.05 else None


def _regular_rate(t: np.ndarray, where: str) -> float:
    dt = np.diff(t)
    if dt.size == 0:
        return 1.0
    rate = 1.0 / float(np.median(dt))
    if np.max(np.abs(dt * rate - 1.0)) > 0.05:
        raise ValueError(
            f"{where}: samples are not evenly spaced (C3D stores one rate); the intervals range from "
            f"{dt.min() * 1e3:.1f} to {dt.max() * 1e3:.1f} ms"
        )
    return rate


def write_c3d(path: str | Path, data: VirtualMarkers, *, units: str = "mm") -> Path:
    """Write markers, angles and events as a C3D file through ezc3d, atomically.

    The first sample is frame 1 of the capture: C3D times count from it, so the events
    are stored relative to the trajectory's first sample (``t - t[0]``) and the trial
    time of that sample is kept in ``POINT:GAITSAM_T0`` (s).
    """
    import tempfile

    import ezc3d

    from gaitsam.io.c3d import LENGTH_TO_METRES

    path = Path(path)
    rate = _regular_rate(data.t, str(path))
    marker_names, angle_names = list(data.markers), list(data.angles)
    labels = marker_names + angle_names
    too_long = [n for n in labels if len(n) > 30]
    if too_long:
        raise ValueError(f"{path}: point labels longer than 30 characters: {too_long}")
    scale = 1.0 / LENGTH_TO_METRES[units]
    n = data.t.size
    points = np.zeros((4, len(labels), n))
    for k, name in enumerate(marker_names):
        points[:3, k] = data.markers[name].T * scale
    for k, name in enumerate(angle_names):
        points[:3, len(marker_names) + k] = data.angles[name].T
    points[3] = 1.0
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = labels
    c3d["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = [
        "gaitsam virtual marker" if k < len(marker_names) else "gaitsam joint angles, clinical signs"
        for k in range(len(labels))
    ]
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [units]
    c3d.add_parameter("POINT", "ANGLES", angle_names)
    c3d.add_parameter("POINT", "ANGLE_UNITS", ["deg"])
    c3d.add_parameter("POINT", "GAITSAM_T0", [float(data.t[0])])
    c3d["data"]["points"] = points
    for label, context, time in data.events:
        relative = time - float(data.t[0])
        if relative < 0:
            continue
        minutes = int(relative // 60)
        c3d.add_event(time=[minutes, relative - 60 * minutes], context=context, label=label, description="gaitsam")
    with tempfile.TemporaryDirectory(prefix="gaitsam-c3d-") as tmp:
        scratch = Path(tmp) / "out.c3d"
        c3d.write(str(scratch))
        return atomic_write_bytes(path, scratch.read_bytes())


def write_trc_markers(path: str | Path, data: VirtualMarkers, *, units: str = "mm") -> Path:
    """The virtual markers as a TRC file (OpenSim's marker format), in R0."""
    from gaitsam.io.trc import write_trc

    return write_trc(path, data.t, data.markers, units=units, data_rate=_regular_rate(data.t, str(path)))
