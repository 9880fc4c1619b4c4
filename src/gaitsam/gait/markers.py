"""Heel, toe and pelvis trajectories from real marker data (C3D) for event detection.

A small adapter on top of ezc3d: marker positions in metres, the lab's vertical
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
TOE_NAMES = ("TOE", "MT2", "TOE2", "MET2")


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


def _units_scale(units: str) -> float:
    u = units.strip().lower()
    if u == "mm":
        return 1e-3
    if u == "cm":
        return 1e-2
    if u == "m":
        return 1.0
    raise MarkerError(f"unknown point units {units!r}; expected mm, cm or m")


def read_c3d_markers(path: str | Path) -> MarkerTrial:
    """Read marker trajectories and stored events from a C3D file with ezc3d."""
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such C3D file")
    c3d = ezc3d.c3d(str(path))
    par = c3d["parameters"]
    labels = [str(s) for s in par["POINT"]["LABELS"]["value"]]
    rate = float(np.asarray(par["POINT"]["RATE"]["value"]).ravel()[0])
    scale = _units_scale(str(np.asarray(par["POINT"]["UNITS"]["value"]).ravel()[0]))
    points = np.asarray(c3d["data"]["points"], dtype=float)  # (4, n_points, n_frames)
    residuals = c3d["data"]["meta_points"]["residuals"][0] if "meta_points" in c3d["data"] else None
    n_frames = points.shape[2]
    first = int(c3d["header"]["points"]["first_frame"])
    t = (first + np.arange(n_frames)) / rate
    markers: dict[str, np.ndarray] = {}
    angles: dict[str, np.ndarray] = {}
    for i, label in enumerate(labels):
        name = label.split(":")[-1].strip()
        if name.endswith("Angles"):
            angles[name] = points[:3, i, :].T.copy()
            continue
        xyz = points[:3, i, :].T * scale
        if residuals is not None:
            xyz[np.asarray(residuals[i]) < 0] = np.nan  # C3D: a negative residual marks an invalid sample
        xyz[np.all(xyz == 0.0, axis=1)] = np.nan  # some writers store occlusions as exact zeros
        markers[name] = xyz
    events: list[tuple[str, str, float]] = []
    if "EVENT" in par and "TIMES" in par["EVENT"]:
        ev = par["EVENT"]
        times = np.asarray(ev["TIMES"]["value"], dtype=float)
        contexts = [str(s) for s in ev["CONTEXTS"]["value"]]
        ev_labels = [str(s) for s in ev["LABELS"]["value"]]
        n_used = int(np.asarray(ev.get("USED", {"value": [len(ev_labels)]})["value"]).ravel()[0])
        for k in range(min(n_used, len(ev_labels))):
            side = {"left": "l", "right": "r"}.get(contexts[k].strip().lower(), contexts[k].strip().lower())
            # TIMES holds (minutes, seconds) per event.
            events.append((side, ev_labels[k].strip(), float(60.0 * times[0, k] + times[1, k])))
    trial = MarkerTrial(t=t, markers=markers, up_axis=2, events=events, source=str(path), angles=angles)
    trial.up_axis = vertical_axis(trial)
    return trial


def _find(markers: dict[str, np.ndarray], prefix: str, names: tuple[str, ...]) -> str | None:
    upper = {k.upper(): k for k in markers}
    for n in names:
        if prefix + n in upper:
            return upper[prefix + n]
    return None


def pelvis_marker(trial: MarkerTrial) -> tuple[np.ndarray, str]:
    """The pelvis point for Zeni's method and a description of what it is."""
    m = trial.markers
    upper = {k.upper(): k for k in m}
    if "SACR" in upper:
        return m[upper["SACR"]], "SACR"
    if "LPSI" in upper and "RPSI" in upper:
        return np.nanmean([m[upper["LPSI"]], m[upper["RPSI"]]], axis=0), "mean of LPSI, RPSI"
    names = [n for n in ("LASI", "RASI", "LPSI", "RPSI") if n in upper]
    if len(names) >= 2:
        return np.nanmean([m[upper[n]] for n in names], axis=0), "mean of " + ", ".join(names)
    raise MarkerError(f"{trial.source}: no pelvis marker (SACR, LPSI/RPSI or ASIS) for Zeni's method")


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
