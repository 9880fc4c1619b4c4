"""A motion-capture marker trial (C3D or TRC) in gaitsam's world frame, cleaned and filtered.

Steps, each reported in :attr:`MocapTrial.notes`:

1. **Read** the markers (metres), the model outputs the file stores (Plug-in-Gait
   ``*Angles``, degrees) and its gait events; labels lose any ``Subject:`` prefix.
2. **Gaps**: a gap of at most ``max_gap_s`` in a marker is filled by a cubic spline
   through its neighbours.  The trial is then cut to the longest stretch in which every
   *required* marker (the pelvis landmarks and the markers of the three unit frames) is
   present; a stretch shorter than ``min_duration_s`` is refused, naming the markers
   and frames that are missing.  Other markers keep their remaining gaps (NaN): the
   same-model reference leaves them out of the frames where they are missing.
3. **World frame**: the lab's vertical axis becomes R0's Y; X is the direction of
   progression (overground: the pelvis' mean horizontal velocity; treadmill: the pelvis'
   mean forward axis, mid-PSIS to mid-ASIS); Z = X × Y points right.  The horizontal
   origin is the mean pelvis position.
4. **A frame travelling with the walker**: an overground trial is expressed in a frame
   moving at the pelvis' mean horizontal velocity, as if the subject walked on a
   treadmill at that speed (:attr:`MocapTrial.belt_speed`).  The frame is inertial (its
   velocity is constant), so accelerometers and gyroscopes read exactly what they would
   in the lab; what changes is only that cameras placed behind a treadmill see the
   subject.  A treadmill trial's belt speed is given, or estimated from the heels'
   stance velocity (:func:`gaitsam.gait.strides.estimate_belt_speed`).
5. **Low-pass**: every marker's valid runs are filtered with a zero-lag 4th-order
   Butterworth filter (``cutoff_hz``, 6 Hz by default: Winter 2009's choice for gait
   markers), so that the unit poses built from them have the two smooth derivatives
   that the IMU signals need.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import butter, filtfilt

from gaitsam.mocap.marker_sets import (
    PELVIS_LANDMARKS,
    MarkerLookup,
    MarkerSet,
    MarkerSetError,
    choose_marker_set,
    landmark_point,
    load_marker_sets,
    unit_frame,
)

FILTER_ORDER = 4
TREADMILL_MAX_PELVIS_SPEED = 0.3
"""m/s: below this mean horizontal pelvis speed the trial is a treadmill trial (as :mod:`gaitsam.gait.events`)."""


class MocapTrialError(ValueError):
    """A marker trial that cannot drive a session; the message names the file, the markers and the fix."""


@dataclass
class MocapTrial:
    """One marker trial in R0 (see the module docstring for every step).

    Attributes
    ----------
    t : (N,) array
        Times (s), 0 at the first kept frame.
    markers : dict of str to (N, 3) array
        Filtered marker positions in the travelling R0 frame (m), NaN where missing.
    rate : float
        Frame rate (Hz).
    marker_set : MarkerSet
    angles : dict of str to (N, 3) array
        Model outputs stored in the file (Plug-in-Gait ``LHipAngles``...), degrees, same frames.
    events : list of (side, label, time)
        The file's gait events, times on :attr:`t`.
    belt_speed : float
        Speed (m/s) at which the stance foot moves backwards in R0.
    overground : bool
    source : str
    start_time : float
        File time (s) of the first kept frame.
    R0_R_lab : (3, 3) array
        Rotation from the lab axes to R0.
    notes : list of str
        What was filled, cut and estimated.
    """

    t: np.ndarray
    markers: dict[str, np.ndarray]
    rate: float
    marker_set: MarkerSet
    angles: dict[str, np.ndarray]
    events: list[tuple[str, str, float]]
    belt_speed: float
    overground: bool
    source: str
    start_time: float
    R0_R_lab: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def lookup(self) -> MarkerLookup:
        return MarkerLookup(self.markers)


@dataclass
class _RawTrial:
    t: np.ndarray
    rate: float
    markers: dict[str, np.ndarray]
    angles: dict[str, np.ndarray]
    events: list[tuple[str, str, float]]
    up_axis: int


def _read(path: Path) -> _RawTrial:
    from gaitsam.gait.markers import MarkerTrial, read_c3d_markers, vertical_axis

    suffix = path.suffix.lower()
    if suffix == ".c3d":
        trial = read_c3d_markers(path)
        rate = 1.0 / float(np.median(np.diff(trial.t))) if trial.t.size > 1 else 0.0
        return _RawTrial(trial.t, rate, trial.markers, trial.angles, trial.events, trial.up_axis)
    if suffix == ".trc":
        from gaitsam.io.trc import read_trc

        data = read_trc(path)
        markers = {name.split(":")[-1].strip(): xyz for name, xyz in data.markers.items()}
        # The Time column is often printed with 3 decimals: rebuild it from DataRate when it agrees.
        t = data.time
        regular = data.time[0] + np.arange(t.size) / data.data_rate
        if np.max(np.abs(regular - t)) < 0.5 / data.data_rate:
            t = regular
        probe = MarkerTrial(t=t, markers=markers, up_axis=1, events=[], source=str(path))
        return _RawTrial(t, float(data.data_rate), markers, {}, [], vertical_axis(probe))
    raise MocapTrialError(f"{path}: not a marker trial; give a .c3d or .trc file")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in ``mask``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def fill_gaps(t: np.ndarray, xyz: np.ndarray, max_gap_samples: int) -> tuple[np.ndarray, int]:
    """Fill interior gaps of at most ``max_gap_samples`` by a cubic spline; returns (filled, count)."""
    ok = np.isfinite(xyz).all(axis=1)
    if ok.all() or np.count_nonzero(ok) < 4:
        return xyz, 0
    out = xyz.copy()
    spline = CubicSpline(t[ok], xyz[ok], axis=0)
    filled = 0
    first, last = np.flatnonzero(ok)[[0, -1]]
    for start, stop in _runs(~ok):
        if start > first and stop <= last and stop - start <= max_gap_samples:
            out[start:stop] = spline(t[start:stop])
            filled += stop - start
    return out, filled


def low_pass(xyz: np.ndarray, rate: float, cutoff_hz: float) -> np.ndarray:
    """Zero-lag Butterworth low-pass of each valid run; runs too short to filter become NaN."""
    b, a = butter(FILTER_ORDER, cutoff_hz / (0.5 * rate))
    pad = 3 * max(len(a), len(b))
    out = np.full_like(xyz, np.nan)
    for start, stop in _runs(np.isfinite(xyz).all(axis=1)):
        if stop - start > pad:
            out[start:stop] = filtfilt(b, a, xyz[start:stop], axis=0)
    return out


def required_points(marker_set: MarkerSet, markers: dict[str, np.ndarray]) -> list[str]:
    """The points a session needs in every frame: the pelvis landmarks and the unit frames' markers."""
    lookup = MarkerLookup(markers)
    points = [landmark_point(marker_set, lookup, name) for name in PELVIS_LANDMARKS]
    for unit, frame in ((u, unit_frame(marker_set, lookup, u)) for u in marker_set.units):
        if frame is None:
            raise MarkerSetError(f"marker set {marker_set.name!r}: the trial has no markers for the {unit} unit")
        points += list(frame.points())
    labels: list[str] = []
    for p in points:
        for label in lookup.labels(p) or []:
            if label not in labels:
                labels.append(label)
    return labels


def load_mocap_trial(
    path: str | Path,
    *,
    marker_set: str | None = None,
    marker_sets: str | Path | None = None,
    cutoff_hz: float = 6.0,
    max_gap_s: float = 0.1,
    min_duration_s: float = 1.0,
    belt_speed: float | None = None,
    lab_rotation: np.ndarray | None = None,
) -> MocapTrial:
    """Read, clean, orient and filter a marker trial (see the module docstring).

    Parameters
    ----------
    path : path
        A ``.c3d`` or ``.trc`` file.
    marker_set : str, optional
        The set's name; by default the shipped (or ``marker_sets``) set that fits best.
    marker_sets : path, optional
        A lab's marker-set TOML, added to the shipped sets.
    cutoff_hz, max_gap_s, min_duration_s : float
    belt_speed : float, optional
        Treadmill trials: the belt speed (m/s); estimated from the heels when omitted.
    lab_rotation : (3, 3) array, optional
        Use this lab-to-R0 rotation instead of finding one (a static trial takes its
        walking trial's, since it has no direction of progression of its own).
    """
    path = Path(path)
    if not path.is_file():
        raise MocapTrialError(f"{path}: file not found")
    raw = _read(path)
    if raw.t.size < 2:
        raise MocapTrialError(f"{path}: fewer than 2 frames")
    rate = raw.rate
    if not cutoff_hz > 0 or cutoff_hz >= 0.5 * rate:
        raise MocapTrialError(f"{path}: cutoff {cutoff_hz} Hz must be > 0 and below half the frame rate ({rate:g} Hz)")
    sets = load_marker_sets(marker_sets)
    try:
        chosen = choose_marker_set(sets, raw.markers, marker_set, source=str(path))
    except MarkerSetError as e:
        raise MocapTrialError(str(e)) from None
    notes = [f"marker set {chosen.name!r}"]

    # Gaps: fill the short ones, then keep the longest stretch with every required marker.
    max_gap = max(0, round(max_gap_s * rate))
    markers: dict[str, np.ndarray] = {}
    for label, xyz in raw.markers.items():
        markers[label], n = fill_gaps(raw.t, np.asarray(xyz, dtype=float), max_gap)
        if n:
            notes.append(f"{label}: {n} missing frames filled (gaps ≤ {max_gap_s:g} s)")
    required = required_points(chosen, markers)
    present = np.all([np.isfinite(markers[label]).all(axis=1) for label in required], axis=0)
    runs = _runs(present)
    if not runs:
        raise MocapTrialError(f"{path}: no frame has all of the required markers {required}")
    start, stop = max(runs, key=lambda r: r[1] - r[0])
    kept_s = (stop - start) / rate
    if kept_s < min_duration_s:
        gaps = {
            label: [(raw.t[a], raw.t[b - 1]) for a, b in _runs(~np.isfinite(markers[label]).all(axis=1))]
            for label in required
        }
        detail = "; ".join(
            f"{k} missing at " + ", ".join(f"{a:.2f}–{b:.2f} s" for a, b in v) for k, v in gaps.items() if v
        )
        if not detail:
            raise MocapTrialError(f"{path}: the trial lasts {kept_s:.2f} s, shorter than {min_duration_s:g} s")
        raise MocapTrialError(
            f"{path}: the longest stretch with every required marker is {kept_s:.2f} s, shorter than "
            f"{min_duration_s:g} s ({detail}); fill the gaps in the capture software or lower min_duration_s"
        )
    if start > 0 or stop < raw.t.size:
        notes.append(
            f"kept frames {start}–{stop - 1} ({raw.t[start]:.2f}–{raw.t[stop - 1]:.2f} s, {kept_s:.2f} s): "
            "every required marker present"
        )
    t_file = raw.t[start:stop]
    markers = {label: xyz[start:stop] for label, xyz in markers.items()}
    angles = {name: np.asarray(a, dtype=float)[start:stop] for name, a in raw.angles.items()}
    t = t_file - t_file[0]

    lookup = MarkerLookup(markers)
    pelvis = {name: lookup.point(landmark_point(chosen, lookup, name)) for name in PELVIS_LANDMARKS}
    centre = (pelvis["asis_r"] + pelvis["asis_l"] + pelvis["mid_psis"]) / 3.0
    up = np.zeros(3)
    up[raw.up_axis] = 1.0
    horizontal = np.eye(3) - np.outer(up, up)
    velocity = np.polyfit(t, centre, 1)[0] @ horizontal
    speed = float(np.linalg.norm(velocity))
    overground = speed > TREADMILL_MAX_PELVIS_SPEED
    if lab_rotation is not None:
        R = np.asarray(lab_rotation, dtype=float)
    else:
        if overground:
            forward = velocity / speed
        else:
            axis = np.mean(0.5 * (pelvis["asis_r"] + pelvis["asis_l"]) - pelvis["mid_psis"], axis=0) @ horizontal
            forward = axis / np.linalg.norm(axis)
        R = np.vstack([forward, up, np.cross(forward, up)])  # rows: R0's X, Y, Z in lab axes
    # R0 positions in a frame that moves with the pelvis' mean horizontal velocity.
    mean_centre = (centre.mean(axis=0) - t.mean() * velocity) @ horizontal
    origin = mean_centre[None, :] + t[:, None] * velocity[None, :]
    markers = {label: (xyz - origin) @ R.T for label, xyz in markers.items()}
    forward_speed = float((R @ velocity)[0])
    if overground:
        notes.append(
            f"overground at {speed:.3f} m/s: expressed in a frame travelling with the pelvis (a treadmill at that speed)"
        )
        speed_of_belt = forward_speed
    else:
        speed_of_belt = belt_speed if belt_speed is not None else None
    markers = {label: low_pass(xyz, rate, cutoff_hz) for label, xyz in markers.items()}
    events = [(side, label, float(time - t_file[0])) for side, label, time in raw.events]
    trial = MocapTrial(
        t=t,
        markers=markers,
        rate=rate,
        marker_set=chosen,
        angles=angles,
        events=[e for e in events if 0.0 <= e[2] <= t[-1]],
        belt_speed=0.0,
        overground=overground,
        source=str(path),
        start_time=float(t_file[0]),
        R0_R_lab=R,
        notes=notes,
    )
    notes.append(f"low-pass {cutoff_hz:g} Hz (zero-lag Butterworth, order {FILTER_ORDER})")
    if speed_of_belt is None:
        speed_of_belt = _estimated_belt_speed(trial) + forward_speed
        notes.append(f"treadmill: belt speed {speed_of_belt:.3f} m/s estimated from the heels' stance velocity")
    trial.belt_speed = float(speed_of_belt)
    return trial


def _estimated_belt_speed(trial: MocapTrial) -> float:
    """Belt speed from the heel markers' mid-stance velocity (Zeni events on the trial)."""
    from gaitsam.gait.events import GaitEventError, detect_gait_events
    from gaitsam.gait.strides import StrideError, estimate_belt_speed

    lookup = trial.lookup()
    heels, toes = {}, {}
    for side in ("r", "l"):
        heel = landmark_point(trial.marker_set, lookup, f"heel_{side}")
        if heel is None:
            raise MocapTrialError(f"{trial.source}: treadmill trial without heel markers: give its belt speed")
        heels[side] = lookup.point(heel)
        toe = landmark_point(trial.marker_set, lookup, f"toe_{side}")
        if toe is not None:
            toes[side] = lookup.point(toe)
    sacrum = lookup.point(landmark_point(trial.marker_set, lookup, "mid_psis"))
    try:
        events = detect_gait_events(trial.t, heels, sacrum, toes or None)
        forward = np.array([1.0, 0.0, 0.0])
        speeds = [
            estimate_belt_speed(trial.t, heels[s], events.heel_strikes[s], events.toe_offs[s], forward) for s in heels
        ]
    except (GaitEventError, StrideError) as e:
        raise MocapTrialError(
            f"{trial.source}: treadmill trial: cannot estimate the belt speed ({e}); give it"
        ) from None
    return float(np.mean(speeds))
