"""Heel, toe and pelvis trajectories from real marker data (C3D) for event detection.

A small adapter on top of :func:`gaitsam.io.c3d.read_c3d`: marker positions in metres, the lab's vertical
axis found from the data, the events stored in the file, and the choice of the
markers Zeni's method needs, with documented substitutes when a lab's marker set
lacks one:

- heel: ``?HEE``; else the lateral malleolus ``?ANK`` (Plug-in-Gait lower body
  without heel markers);
- toe: ``?TOE``;
- pelvis: ``SACR``; else the mean of ``LPSI``/``RPSI``; else of the ASIS/PSIS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HEEL_NAMES = ("HEE", "HEEL", "FCC", "CAL")
HEEL_SUBSTITUTES = ("ANK", "LMAL", "LM")
TOE_NAMES = ("TOE", "TO", "MT2", "TOE2", "MET2", "MT1", "FM1")
PELVIS_NAMES = ("SACR", "SACRUM", "VSAC", "SAC")


def _normalised(name: str) -> str:
    """Marker name without separators, upper case: ``R_HEEL`` → ``RHEEL``, ``R.TO`` → ``RTO``."""
    return "".join(c for c in name.upper() if c.isalnum())


class MarkerError(ValueError):
    """Marker data that cannot be used; the message names the file and the missing marker."""


@dataclass
class MarkerTrial:
    """Marker trajectories of one trial.

    Attributes
    ----------
    t : (N,) array
        Times (s) of the frames, the first frame at ``first_frame / rate``.
    markers : dict name → (N, 3)
        Positions (m) in the lab frame; occluded samples are NaN.  Names have any
        ``subject:`` prefix removed.
    up_axis : int
        Index of the lab's vertical axis (found from the data).
    events : list of (side, label, time)
        Events stored in the file, e.g. ``("l", "Foot Strike", 0.57)``.
    source : str
        The file it came from.
    angles : dict name → (N, 3)
        Model outputs stored as points whose label ends in ``Angles`` (Plug-in-Gait
        ``LPelvisAngles``...), in degrees, unscaled.
    """

    t: np.ndarray
    markers: dict[str, np.ndarray]
    up_axis: int
    events: list[tuple[str, str, float]]
    source: str
    angles: dict[str, np.ndarray] = field(default_factory=dict)

    def stored_events(self, side: str, label: str) -> np.ndarray:
        """Times of the stored events of ``side`` ("r"/"l") with ``label`` ("Foot Strike", "Foot Off")."""
        return np.array(sorted(time for s, lab, time in self.events if s == side and lab == label))


def read_c3d_markers(path: str | Path) -> MarkerTrial:
    """Markers (m), Plug-in-Gait angles (deg) and stored events of a C3D file.

    Reads through :func:`gaitsam.io.c3d.read_c3d` (ezc3d): markers are the points in
    metres, angles the model outputs in degrees whose label ends in ``Angles``.
    """
    from gaitsam.io.c3d import read_c3d

    data = read_c3d(path)
    markers: dict[str, np.ndarray] = {}
    angles: dict[str, np.ndarray] = {}
    for i, (label, unit) in enumerate(zip(data.point_labels, data.point_units)):
        name = label.split(":")[-1].strip()
        xyz = data.points[:, i, :].copy()
        if unit == "m":
            xyz[np.all(xyz == 0.0, axis=1)] = np.nan  # some writers store occlusions as exact zeros
            # A label can repeat (several bodies in one file): keep the best-tracked trajectory.
            if name not in markers or np.isnan(markers[name]).sum() > np.isnan(xyz).sum():
                markers[name] = xyz
        elif name.endswith("Angles") and unit.lower().startswith("deg"):
            angles[name] = xyz
    side_code = {"left": "l", "right": "r"}
    events = [(side_code.get(e.side, e.side), e.label, e.time) for e in data.events]
    trial = MarkerTrial(t=data.point_time, markers=markers, up_axis=2, events=events, source=str(path), angles=angles)
    trial.up_axis = vertical_axis(trial)
    return trial


def _find(markers: dict[str, np.ndarray], prefix: str, names: tuple[str, ...]) -> str | None:
    normalised = {_normalised(k): k for k in markers}
    for n in names:
        if prefix + n in normalised:
            return normalised[prefix + n]
    return None


def pelvis_marker(trial: MarkerTrial) -> tuple[np.ndarray, str]:
    """The pelvis point for Zeni's method and a description of what it is."""
    m = trial.markers
    sacrum = _find(m, "", PELVIS_NAMES)
    if sacrum is not None:
        return m[sacrum], sacrum
    psis = [_find(m, side, ("PSI", "PSIS")) for side in ("L", "R")]
    if all(psis):
        return np.nanmean([m[n] for n in psis], axis=0), f"mean of {psis[0]}, {psis[1]}"
    names = [n for n in (_find(m, side, (kind,)) for kind in ("ASI", "ASIS") for side in ("L", "R")) if n]
    if len(names) >= 2:
        return np.nanmean([m[n] for n in names], axis=0), "mean of " + ", ".join(names)
    raise MarkerError(f"{trial.source}: no pelvis marker (SACR/SACRUM, LPSI/RPSI or ASIS) for Zeni's method")


def foot_markers(trial: MarkerTrial, side: str) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Heel (or its substitute) and toe trajectories of ``side``, and which heel marker was used."""
    prefix = {"r": "R", "l": "L"}[side]
    heel = _find(trial.markers, prefix, HEEL_NAMES)
    what = heel
    if heel is None:
        heel = _find(trial.markers, prefix, HEEL_SUBSTITUTES)
        if heel is None:
            raise MarkerError(f"{trial.source}: no {prefix}HEE (or {prefix}ANK substitute) marker")
        what = f"{heel} (substitute for the missing heel marker)"
    toe = _find(trial.markers, prefix, TOE_NAMES)
    return trial.markers[heel], (trial.markers[toe] if toe else None), str(what)


def vertical_axis(trial: MarkerTrial) -> int:
    """The lab axis along which the pelvis sits highest above the feet (Y-up or Z-up labs)."""
    try:
        pelvis, _ = pelvis_marker(trial)
        feet = [foot_markers(trial, s)[0] for s in ("r", "l")]
    except MarkerError:
        return 2
    diff = np.nanmean(pelvis - np.nanmean(feet, axis=0), axis=0)
    return int(np.argmax(np.abs(diff)))
