"""Strides and spatio-temporal parameters from heel trajectories and gait events.

Stride length
-------------
Overground, a stride's length is the horizontal distance travelled by the heel
between two consecutive heel strikes of the same foot.

On a treadmill the heel comes back to nearly the same lab position at every
strike, so the distance walked on the belt has to be added (Supakkul 2017, the
paper's ref. [39])::

    stride_length = v_belt · T_stride + (heel(HS_{k+1}) − heel(HS_k)) · d

with ``d`` the direction of progression: the second term corrects for the
subject drifting forwards or backwards on the belt during the stride.
Supakkul's step approach, which needs no belt speed, is also reported
(``stride_length_steps_m``, treadmill only): the heel-to-heel distance
``(heel_A − heel_B) · d`` at each heel strike, summed over the two steps of the
stride.  It is shorter than the stride by the forward travel of the trailing heel
after heel-off (it has risen and rolled over the toes by the other foot's strike):
about 5–6 cm on simulated and Gait2392 gait, so use it for its insensitivity to
belt-speed errors, not as an unbiased length.

Step length (``step_length_m``) is the distance between consecutive foot
placements: from the other heel where it struck last to this heel where it
strikes now, along ``d``; on a treadmill both positions are taken in the belt's
frame (``+ v_belt · Δt``), so two consecutive steps add up to the stride.  Step
width is the distance between the two heels perpendicular to ``d`` in the
horizontal plane, at this foot's strike.

Belt speed is given, or estimated from the heel velocity during mid-stance
(20–80 % of each stance phase, when the heel rides on the belt).

Symmetry index (Robinson et al. 1987): ``SI = 2 (R − L) / (R + L) × 100 %``.

References
----------
.. [1] K. Supakkul, "Using positional heel-marker data to more accurately
   calculate stride length for treadmill walking: a step length approach",
   arXiv:1710.09030, 2017.
.. [2] R. O. Robinson, W. Herzog, B. M. Nigg, "Use of force platform variables to
   quantify the effects of chiropractic manipulation on gait symmetry",
   J. Manipulative Physiol. Ther. 10:172–176, 1987.
"""

from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass, fields

import numpy as np

from gaitsam.conventions import UP_AXIS
from gaitsam.gait.events import GaitEvents, UniformGrid

STRIDE_COLUMNS = (
    "side",
    "index",
    "heel_strike_s",
    "next_heel_strike_s",
    "toe_off_s",
    "stride_time_s",
    "cadence_steps_per_min",
    "stance_percent",
    "swing_percent",
    "stride_length_m",
    "stride_length_steps_m",
    "step_length_m",
    "step_width_m",
)


class StrideError(ValueError):
    """Strides that cannot be measured; the message says why."""


@dataclass
class Stride:
    """One stride of one foot; lengths in metres, times in seconds (NaN when not measurable)."""

    side: str
    index: int
    heel_strike_s: float
    next_heel_strike_s: float
    toe_off_s: float
    stride_time_s: float
    cadence_steps_per_min: float
    stance_percent: float
    swing_percent: float
    stride_length_m: float
    stride_length_steps_m: float
    step_length_m: float
    step_width_m: float


def _at(t: np.ndarray, p: np.ndarray, time: float) -> np.ndarray:
    return np.array([np.interp(time, t, p[:, j]) for j in range(p.shape[1])])


def _direction_at(t: np.ndarray, directions: np.ndarray, time: float) -> np.ndarray:
    d = _at(t, directions, time)
    return d / np.linalg.norm(d)


def estimate_belt_speed(
    t: np.ndarray,
    heel: np.ndarray,
    heel_strikes: np.ndarray,
    toe_offs: np.ndarray,
    direction: np.ndarray,
) -> float:
    """Treadmill belt speed (m/s) from the heel velocity in mid-stance.

    For every stance phase (heel strike to the next toe-off of the same foot) the
    median of ``−v_heel · d`` over 20–80 % of the phase is taken; the belt speed is
    the median over stance phases.
    """
    grid = UniformGrid(t)  # a velocity over uneven samples (an estimator's output times) is noise
    t = grid.t
    d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    v = np.gradient(grid.to_grid(np.asarray(heel, dtype=float)), grid.dt, axis=0) @ d
    speeds = []
    for hs in heel_strikes:
        later = toe_offs[toe_offs > hs]
        if later.size == 0:
            continue
        to = later[0]
        sel = (t >= hs + 0.2 * (to - hs)) & (t <= hs + 0.8 * (to - hs))
        if np.count_nonzero(sel) >= 2:
            speeds.append(np.median(-v[sel]))
    if not speeds:
        raise StrideError("no complete stance phase (heel strike followed by toe-off) to estimate the belt speed from")
    speed = float(np.median(speeds))
    if speed <= 0.0:
        raise StrideError(
            f"estimated belt speed {speed:.3f} m/s is not positive: the heel does not move backwards in stance "
            "(overground trial, or the progression direction is reversed)"
        )
    return speed


def measure_strides(
    t: np.ndarray,
    heels: dict[str, np.ndarray],
    events: GaitEvents,
    directions: np.ndarray,
    *,
    belt_speed: float | None = None,
    up_axis: int = UP_AXIS,
) -> list[Stride]:
    """Spatio-temporal parameters of every accepted stride of each foot.

    Parameters
    ----------
    t : (N,) array
        Times (s).
    heels : dict side → (N, 3)
        Heel positions (m) per side ("r", "l").
    events : GaitEvents
        From :func:`gaitsam.gait.events.detect_gait_events`.
    directions : (N, 3)
        Direction of progression per sample (horizontal unit vectors).
    belt_speed : float, optional
        Treadmill belt speed (m/s); required for treadmill stride lengths
        (``events.overground`` False), ignored overground.
    """
    t = np.asarray(t, dtype=float)
    if not events.overground and belt_speed is None:
        raise StrideError("treadmill trial: give belt_speed (or estimate it with estimate_belt_speed)")
    up = np.zeros(3)
    up[up_axis] = 1.0
    out: list[Stride] = []
    for side, stride_list in events.strides.items():
        heel = np.asarray(heels[side], dtype=float)
        other = "l" if side == "r" else "r"
        other_heel = heels.get(other)
        other_hs = events.heel_strikes.get(other, np.array([]))
        for k, (a, b) in enumerate(stride_list):
            to_in = events.toe_offs[side][(events.toe_offs[side] > a) & (events.toe_offs[side] < b)]
            toe_off = float(to_in[0]) if to_in.size else float("nan")
            T = b - a
            d = _direction_at(t, directions, a)
            disp = _at(t, heel, b) - _at(t, heel, a)
            if events.overground:
                disp[up_axis] = 0.0
                length = float(np.linalg.norm(disp))
            else:
                length = float(belt_speed * T + disp @ d)
            step_length = step_width = steps = float("nan")
            if other_heel is not None:
                other_heel = np.asarray(other_heel, dtype=float)
                # The contralateral strike inside this stride ends the other foot's step.
                mid = other_hs[(other_hs > a) & (other_hs < b)]
                lateral = np.cross(up, d)
                sep_a = _at(t, heel, a) - _at(t, other_heel, a)
                step_width = float(abs(sep_a @ lateral))
                before = other_hs[other_hs < a]
                if before.size and a - before[-1] < T:
                    placed = _at(t, other_heel, before[-1])
                    belt_travel = 0.0 if events.overground else belt_speed * (a - before[-1])
                    step_length = float((_at(t, heel, a) - placed) @ d + belt_travel)
                if mid.size == 1 and not events.overground:
                    # Supakkul's stride = the other foot's step (ending at its strike) + this foot's step
                    # (ending at the next strike); the step approach is a treadmill method.
                    sep_mid = _at(t, other_heel, mid[0]) - _at(t, heel, mid[0])
                    sep_b = _at(t, heel, b) - _at(t, other_heel, b)
                    steps = float(
                        sep_mid @ _direction_at(t, directions, mid[0]) + sep_b @ _direction_at(t, directions, b)
                    )
            stance = 100.0 * (toe_off - a) / T
            out.append(
                Stride(
                    side=side,
                    index=k,
                    heel_strike_s=float(a),
                    next_heel_strike_s=float(b),
                    toe_off_s=toe_off,
                    stride_time_s=float(T),
                    cadence_steps_per_min=float(120.0 / T),
                    stance_percent=float(stance),
                    swing_percent=float(100.0 - stance),
                    stride_length_m=length,
                    stride_length_steps_m=steps,
                    step_length_m=step_length,
                    step_width_m=step_width,
                )
            )
    return out


def symmetry_index(right: float, left: float) -> float:
    """Robinson's symmetry index ``2 (R − L) / (R + L) × 100`` (%); 0 is perfect symmetry."""
    total = right + left
    if not np.isfinite(total) or total == 0.0:
        return float("nan")
    return float(200.0 * (right - left) / total)


SUMMARY_FIELDS = (
    "stride_time_s",
    "cadence_steps_per_min",
    "stance_percent",
    "swing_percent",
    "stride_length_m",
    "step_length_m",
    "step_width_m",
)


def spatiotemporal_summary(strides: list[Stride], *, belt_speed: float | None = None) -> dict:
    """Mean, SD and count per side of each parameter, walking speed, and symmetry indices."""
    if not strides:
        raise StrideError("no accepted strides: nothing to summarise")
    out: dict = {"n_strides": {}, "sides": {}, "symmetry_index_percent": {}}
    for side in ("r", "l"):
        sel = [s for s in strides if s.side == side]
        out["n_strides"][side] = len(sel)
        if not sel:
            continue
        stats = {}
        for name in SUMMARY_FIELDS:
            x = np.array([getattr(s, name) for s in sel], dtype=float)
            x = x[np.isfinite(x)]
            stats[name] = {
                "mean": float(x.mean()) if x.size else None,
                "sd": float(x.std(ddof=1)) if x.size > 1 else None,
                "n": int(x.size),
            }
        out["sides"][side] = stats
    if "r" in out["sides"] and "l" in out["sides"]:
        for name in SUMMARY_FIELDS:
            r = out["sides"]["r"][name]["mean"]
            l = out["sides"]["l"][name]["mean"]
            if r is not None and l is not None:
                out["symmetry_index_percent"][name] = symmetry_index(r, l)
    lengths = np.array([s.stride_length_m for s in strides])
    times = np.array([s.stride_time_s for s in strides])
    out["walking_speed_m_per_s"] = float(np.sum(lengths) / np.sum(times))
    out["belt_speed_m_per_s"] = belt_speed
    return out


def strides_to_csv(strides: list[Stride]) -> str:
    """CSV text of strides, one row each, columns :data:`STRIDE_COLUMNS`."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(STRIDE_COLUMNS)
    names = [f.name for f in fields(Stride)]
    assert tuple(names) == STRIDE_COLUMNS
    for s in strides:
        row = asdict(s)
        writer.writerow([f"{row[c]:.6g}" if isinstance(row[c], float) else row[c] for c in STRIDE_COLUMNS])
    return buf.getvalue()
