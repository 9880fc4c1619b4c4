"""Gait events from a force plate's vertical ground-reaction force: the lab's reference.

A foot is in contact while the vertical force it puts on the plate exceeds the
plate's noise.  Two thresholds do two jobs:

- a *detection* threshold (20 N by default) finds stance phases reliably: far
  above the noise, it never fires on a noise spike;
- an *onset* threshold, ``baseline + k·σ`` of the unloaded plate (``k = 3`` by
  default, the usual onset criterion), dates each contact: the force is walked
  back from the detection crossing to where it left the noise, and the crossing is
  interpolated between samples.

The distinction matters at heel strike.  On the csu-hmc treadmill recording
(``../shared/data/treadmill``) the heel touches the belt with 2–10 N for 30–50 ms
before the limb is loaded, so a fixed 20 N threshold dates the contact 40–55 ms
after the heel's kinematic landing, and a 3σ onset (2 N there) 0–25 ms.  A fixed
threshold also means different things on a quiet plate (σ ≈ 0.7 N) and a noisy
one (σ ≈ 7 N): the onset threshold follows the plate.

References
----------
Hodges & Bui, "A comparison of computer-based methods for the determination of
onset of muscle activity using surface electromyography", EEG Clin.
Neurophysiol. 101:511–519, 1996 (onset as baseline + k SD).
Zeni, Richards & Higginson, Gait & Posture 27:710–714, 2008 (force-plate events
as the reference for kinematic ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaitsam.gait.events import GaitEventError, RejectedEvent

MAD_TO_SD = 1.4826
"""σ of a normal distribution per median absolute deviation."""

DEBOUNCE_S = 0.02
"""s: threshold crossings this close together are one (noise at the edge of a stance)."""


@dataclass
class ForcePlateEvents:
    """Contacts and toe-offs of the feet on one plate, with how they were found.

    Attributes
    ----------
    contacts, toe_offs : ndarray
        Onset and end of each accepted stance phase (s), interpolated between samples.
        A stance cut by the start or end of the recording has no contact or no toe-off.
    detection_contacts : ndarray
        The first sample above ``detect_threshold_n`` of each accepted stance (s).
    baseline_n, noise_sd_n : float
        Median and robust SD (1.4826 × MAD) of the unloaded plate.
    onset_threshold_n, detect_threshold_n : float
    rejected : list of RejectedEvent
        Force bursts too short to be a stance (noise spikes, a brush of the other foot).
    """

    contacts: np.ndarray
    toe_offs: np.ndarray
    detection_contacts: np.ndarray
    baseline_n: float
    noise_sd_n: float
    onset_threshold_n: float
    detect_threshold_n: float
    rejected: list[RejectedEvent] = field(default_factory=list)


def _crossing(t: np.ndarray, f: np.ndarray, i: int, level: float) -> float:
    """Time where ``f`` crosses ``level`` between samples ``i`` and ``i + 1`` (linear)."""
    a, b = f[i], f[i + 1]
    w = 0.0 if b == a else (level - a) / (b - a)
    return float(t[i] + np.clip(w, 0.0, 1.0) * (t[i + 1] - t[i]))


def force_plate_events(
    t: np.ndarray,
    vertical_force: np.ndarray,
    *,
    detect_threshold_n: float = 20.0,
    onset_sd: float = 3.0,
    min_stance_s: float = 0.15,
    min_swing_s: float = 0.1,
    source: str = "vertical force",
) -> ForcePlateEvents:
    """Contacts and toe-offs from one plate's vertical force (N, positive when loaded).

    Parameters
    ----------
    t, vertical_force : array (n,)
        Sample times (s, increasing) and vertical force (N).
    detect_threshold_n : float
        Force that marks a stance phase for certain.
    onset_sd : float
        The onset threshold in noise SDs above the unloaded baseline (capped at the
        detection threshold).
    min_stance_s, min_swing_s : float
        Force bursts shorter than ``min_stance_s`` are rejected (reported); dips
        below the threshold shorter than ``min_swing_s`` do not end a stance.
    source : str
        Named in error messages (the file and column).
    """
    t = np.asarray(t, dtype=float)
    f = np.asarray(vertical_force, dtype=float)
    if t.ndim != 1 or f.shape != t.shape or t.size < 10:
        raise GaitEventError(
            f"{source}: need matching 1-D time and force arrays of 10+ samples, got {t.shape}, {f.shape}"
        )
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise GaitEventError(f"{source}: sample times must be finite and increasing")
    if not np.all(np.isfinite(f)):
        bad = int(np.flatnonzero(~np.isfinite(f))[0])
        raise GaitEventError(f"{source}: force is not finite at sample {bad} (t = {t[bad]:.3f} s); fill or trim it")
    if detect_threshold_n <= 0 or onset_sd <= 0:
        raise GaitEventError(f"{source}: detect_threshold_n and onset_sd must be positive")
    peak = float(np.max(f))
    if peak < 2.0 * detect_threshold_n:
        lowest = float(np.min(f))
        hint = (
            "the plate reports the reaction as negative: pass -force"
            if -lowest >= 2.0 * detect_threshold_n
            else "expected newtons (body weight is hundreds of N); convert the units or lower detect_threshold_n"
        )
        raise GaitEventError(f"{source}: the force never exceeds {2 * detect_threshold_n:g} N (max {peak:.3g}): {hint}")

    loaded = f > detect_threshold_n
    starts = list(np.flatnonzero(~loaded[:-1] & loaded[1:]) + 1)
    ends = list(np.flatnonzero(loaded[:-1] & ~loaded[1:]) + 1)
    if loaded[0]:
        starts.insert(0, 0)
    if loaded[-1]:
        ends.append(t.size)
    runs = [[s, e] for s, e in zip(starts, ends)]

    def merge(runs: list[list[int]], gap_s: float) -> list[list[int]]:
        out: list[list[int]] = []
        for run in runs:
            if out and t[run[0]] - t[out[-1][1] - 1] < gap_s:
                out[-1][1] = run[1]
            else:
                out.append(list(run))
        return out

    # Noise makes the force cross the threshold several times within a few ms at the
    # start and end of a stance: those crossings belong to it.  Then bursts too short to
    # be a stance are rejected, and only then may a short dip (double-support noise)
    # join two stances, so that a chain of noise spikes never grows into one.
    runs = merge(runs, DEBOUNCE_S)
    rejected, stances = [], []
    for s, e in runs:
        if t[e - 1] - t[s] < min_stance_s and s > 0 and e < t.size:
            rejected.append(RejectedEvent(float(t[s]), "stance", f"force burst of {1000 * (t[e - 1] - t[s]):.0f} ms"))
        else:
            stances.append([s, e])
    stances = merge(stances, min_swing_s)

    # The unloaded plate: samples at least 50 ms from any stance phase.
    margin = max(1, round(0.05 / float(np.median(np.diff(t)))))
    unloaded = np.ones(t.size, dtype=bool)
    for s, e in runs:
        unloaded[max(0, s - margin) : min(t.size, e + margin)] = False
    if np.count_nonzero(unloaded) < 10:
        raise GaitEventError(
            f"{source}: the plate is never unloaded (fewer than 10 samples below {detect_threshold_n:g} N away "
            "from stance): both feet on one plate, or a force offset; zero the plate or use a per-foot plate"
        )
    baseline = float(np.median(f[unloaded]))
    noise = float(MAD_TO_SD * np.median(np.abs(f[unloaded] - baseline)))
    onset = min(baseline + onset_sd * noise, detect_threshold_n)

    contacts, toe_offs, detected = [], [], []
    for s, e in stances:
        if s > 0:
            i = s - 1
            while i > 0 and f[i] > onset:
                i -= 1
            contacts.append(_crossing(t, f, i, onset))
            detected.append(float(t[s]))
        if e < t.size:
            j = e
            while j < t.size - 1 and f[j] > onset:
                j += 1
            toe_offs.append(_crossing(t, f, j - 1, onset))
    return ForcePlateEvents(
        contacts=np.array(contacts),
        toe_offs=np.array(toe_offs),
        detection_contacts=np.array(detected),
        baseline_n=baseline,
        noise_sd_n=noise,
        onset_threshold_n=float(onset),
        detect_threshold_n=float(detect_threshold_n),
        rejected=rejected,
    )
