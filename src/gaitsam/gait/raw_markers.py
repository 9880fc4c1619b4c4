"""Gait from the raw marker observations of a session, without any estimator.

The paper's "raw data" column (Mallat et al. 2021, Table II): stride lengths from the
VIMU markers themselves, as the cameras saw them, to show what the fusion adds.  Each
unit's position is its central marker's, or a side marker's carried to the central one
through the bracelet calibration (Eq. 2, the c2 route), averaged over the cameras that
saw it in a capture, on a uniform grid at the camera rate.  Captures in which no camera
saw a unit are gaps: the event detector bridges them and rejects events found inside
(:class:`gaitsam.gait.events.ZeniEventDetector`); a stride whose toe-off fell in a gap
keeps its length.  The heel and sacrum units stand in
for the heel and sacrum points; there is no toe, so toe-offs come from the heel.
"""

from __future__ import annotations

import numpy as np

from gaitsam.conventions import MARKER_ROLES, UP_AXIS
from gaitsam.gait.analysis import GaitAnalysis, analyse_markers
from gaitsam.gait.markers import MarkerTrial

RAW_MARKER_NAMES = {"heel_r": "RHEE", "heel_l": "LHEE", "sacrum": "SACR"}
"""The marker names the raw unit trajectories take (those :mod:`gaitsam.gait.markers` looks for)."""


def raw_unit_positions(session, unit: str, t_grid: np.ndarray) -> np.ndarray:
    """Position (m) of ``unit`` from its raw marker observations on ``t_grid`` (camera clock).

    Each observation counts in the grid cell whose centre is nearest to its time; a
    cell with several (both cameras, several markers) holds their mean; a cell with
    none is NaN.
    """
    obs = session.markers.for_unit(unit)
    out = np.full((t_grid.size, 3), np.nan)
    if not len(obs) or unit not in session.subject.units:
        return out
    placement = session.subject.units[unit]
    W = obs.poses()
    centre = np.empty((len(obs), 3))
    for role in MARKER_ROLES:
        rows = obs.role == role
        if rows.any():
            centre[rows] = (W[rows] @ np.linalg.inv(placement.unit_T_marker(role)))[:, :3, 3]
    dt = t_grid[1] - t_grid[0]
    idx = np.rint((obs.t - t_grid[0]) / dt).astype(int)
    ok = (idx >= 0) & (idx < t_grid.size)
    sums = np.zeros((t_grid.size, 3))
    counts = np.zeros(t_grid.size)
    np.add.at(sums, idx[ok], centre[ok])
    np.add.at(counts, idx[ok], 1.0)
    seen = counts > 0
    out[seen] = sums[seen] / counts[seen, None]
    return out


def raw_marker_gait(session, *, rate_hz: float | None = None, detector_options: dict | None = None) -> GaitAnalysis:
    """Events and strides of ``session`` from its raw heel and sacrum markers.

    ``rate_hz`` defaults to the cameras' frame rate (the median interval between a
    camera's frames).  The session's belt speed decides treadmill or overground walking.
    """
    obs = session.markers
    if not len(obs):
        raise ValueError(f"session {session.name!r} has no marker observations")
    if rate_hz is None:
        first = obs.for_camera(obs.camera_names()[0])
        rate_hz = 1.0 / float(np.median(np.diff(np.unique(first.t))))
    t = np.arange(float(obs.t.min()), float(obs.t.max()), 1.0 / rate_hz)
    markers = {name: raw_unit_positions(session, unit, t) for unit, name in RAW_MARKER_NAMES.items()}
    trial = MarkerTrial(t=t, markers=markers, up_axis=UP_AXIS, events=[], source=f"raw VIMU markers of {session.name}")
    # The heel markers are lost just after toe-off (they face the floor): a stride whose
    # toe-off fell in such a gap still has its two heel strikes, and its length.
    options = {"require_toe_off": False, **(detector_options or {})}
    return analyse_markers(trial, session=session.name, belt_speed=session.belt_speed, detector_options=options)
