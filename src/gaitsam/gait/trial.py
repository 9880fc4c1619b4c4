"""Gait analysis of one trial's trajectory: what a results folder records besides the estimate.

- :func:`analyse_gait`: gait events (Zeni et al. 2008) from forward kinematics of the
  estimated angles (paper Sec. II.E), then strides, GDI and GPS where
  :mod:`gaitsam.gait` provides them, with notes on what is missing and why;
- :func:`truth_metrics` and :func:`stride_errors`: the comparison with a simulated
  session's truth (per-DoF RMSD/CC, Table I rows, stride-length errors, Table II).

Works on any :class:`~gaitsam.trajectory.Trajectory`; imports no estimator.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam.config import to_plain
from gaitsam.trajectory import Trajectory


def analyse_gait(
    trajectory: Trajectory, subject: Any, *, belt_speed: float | None = None, session_name: str = ""
) -> dict:
    """Gait events (and strides, GDI, GPS where :mod:`gaitsam.gait` provides them) of a trajectory.

    Sacrum, heel and toe positions come from forward kinematics of the estimated
    angles, as in the paper (Sec. II.E): events follow Zeni et al. 2008.

    Returns
    -------
    dict
        ``events`` (heel strikes, toe-offs, strides per side, or None), ``strides``
        (list of row dicts or None), ``gdi`` (dict or None) and ``notes`` (why a part
        is missing).
    """
    from gaitsam.gait.events import GaitEventError, detect_gait_events
    from gaitsam.model import LowerLimbModel

    out: dict[str, Any] = {"events": None, "strides": None, "gdi": None, "notes": []}
    model = LowerLimbModel(subject)
    points = {name: model.point_positions_batch(trajectory.q, name) for name in ("sacrum", "heel_r", "heel_l")}
    toes = {}
    for side in ("r", "l"):
        try:
            toes[side] = model.point_positions_batch(trajectory.q, f"toe_{side}")
        except (KeyError, ValueError):
            pass
    try:
        events = detect_gait_events(
            trajectory.t,
            {"r": points["heel_r"], "l": points["heel_l"]},
            points["sacrum"],
            toes or None,
            belt_speed=belt_speed,
        )
    except GaitEventError as e:
        out["notes"].append(f"no gait events: {e}")
        return out
    out["notes"].extend(events.notes)
    out["events"] = {
        "heel_strikes": {s: v.tolist() for s, v in events.heel_strikes.items()},
        "toe_offs": {s: v.tolist() for s, v in events.toe_offs.items()},
        "strides": {s: [list(p) for p in v] for s, v in events.strides.items()},
        "rejected": {s: [dataclasses.asdict(r) for r in v] for s, v in events.rejected.items()},
        "overground": bool(events.overground),
    }
    out["strides"] = _strides(trajectory, events, points, belt_speed, out["notes"])
    out["gdi"] = _gdi(trajectory, events, points, toes, session_name, out["notes"])
    return out


def _optional(module: str, notes: list[str]) -> Any | None:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        notes.append(f"{module} is not installed in this version; its outputs are absent")
        return None


def _strides(trajectory, events, points, belt_speed, notes) -> list[dict] | None:
    strides = _optional("gaitsam.gait.strides", notes)
    if strides is None:
        return None
    from gaitsam.gait.events import progression_directions

    heels = {"r": points["heel_r"], "l": points["heel_l"]}
    directions, _ = progression_directions(
        trajectory.t, points["sacrum"], points["heel_r"], overground=events.overground
    )
    if not events.overground and belt_speed is None:
        try:
            belt_speed = strides.estimate_belt_speed(
                trajectory.t, heels["r"], events.heel_strikes["r"], events.toe_offs["r"], directions[0]
            )
            notes.append(f"belt speed not in the session; estimated {belt_speed:.3f} m/s from the heel in stance")
        except strides.StrideError as e:
            notes.append(f"no stride lengths: {e}")
            return None
    try:
        rows = strides.measure_strides(trajectory.t, heels, events, directions, belt_speed=belt_speed)
    except strides.StrideError as e:
        notes.append(f"no strides: {e}")
        return None
    return [to_plain(dataclasses.asdict(r)) for r in rows]


_GDI_BASIS_CACHE: dict[str, Any] = {}


def _gdi_basis(gdi_mod: Any) -> Any:
    """The shipped GDI basis; when only the controls table ships, built from it once."""
    if "basis" not in _GDI_BASIS_CACHE:
        try:
            basis = gdi_mod.GdiBasis.load()
        except FileNotFoundError:
            from gaitsam.gait.stride_table import read_stride_table

            controls = Path(gdi_mod.DEFAULT_BASIS_PATH).with_name("fukuchi2018_controls_gdi9_strides.csv")
            basis = gdi_mod.build_gdi_basis(read_stride_table(controls), source=f"{controls.name} (Fukuchi 2018)")
        _GDI_BASIS_CACHE["basis"] = basis
    return _GDI_BASIS_CACHE["basis"]


def stride_kinematics(trajectory: Trajectory, events: Any, points: dict, toes: dict, session: str) -> list:
    """The 9 GDI/GPS variables of every accepted stride, cycle-normalised (101 points, deg)."""
    from gaitsam.gait.events import progression_directions
    from gaitsam.gait.normalise import normalise_cycle
    from gaitsam.gait.stride_table import StrideKinematics
    from gaitsam.gait.variables import foot_progression_angle, gait_variables_from_coordinates

    directions, _ = progression_directions(
        trajectory.t, points["sacrum"], points["heel_r"], overground=events.overground
    )
    out = []
    for side in ("r", "l"):
        if side not in toes:
            continue
        fpa = foot_progression_angle(points[f"heel_{side}"], toes[side], directions, side)
        for k, (a, b) in enumerate(events.strides.get(side, [])):
            q_cycle = normalise_cycle(trajectory.t, trajectory.q, a, b)
            fpa_cycle = normalise_cycle(trajectory.t, fpa, a, b)
            variables = gait_variables_from_coordinates(q_cycle, side, fpa_cycle)
            out.append(StrideKinematics(session=session, side=side, stride=str(k), variables=variables))
    return out


def _gdi(trajectory, events, points, toes, session_name, notes) -> dict | None:
    gdi_mod = _optional("gaitsam.gait.gdi", notes)
    gps_mod = _optional("gaitsam.gait.gps", notes)
    if gdi_mod is None:
        return None
    if not toes:
        notes.append("no toe landmarks in the model: foot progression, GDI and GPS are absent")
        return None
    strides = stride_kinematics(trajectory, events, points, toes, session_name)
    if not strides:
        notes.append("no accepted strides: GDI and GPS are absent")
        return None
    try:
        basis = _gdi_basis(gdi_mod)
    except (FileNotFoundError, ValueError) as e:
        notes.append(f"no GDI basis: {e}")
        return None
    scores = np.asarray(gdi_mod.gait_deviation_index(strides, basis), dtype=float)
    out: dict[str, Any] = {"basis": basis.source, "n_controls": basis.n_controls}
    for side in ("r", "l"):
        sel = np.array([s.side == side for s in strides])
        if sel.any():
            x = scores[sel]
            out[side] = {
                "gdi": float(x.mean()),
                "sd": float(x.std(ddof=1)) if x.size > 1 else None,
                "n_strides": int(x.size),
                "per_stride": x.tolist(),
            }
    if gps_mod is not None:
        try:
            normative = gps_mod.load_schwartz2008()
        except (FileNotFoundError, ValueError) as e:
            notes.append(f"no GPS: {e}")
        else:
            rows = gps_mod.score_strides(strides, normative)
            gps = {"normative": normative.name}
            for side in ("r", "l"):
                sel = [r["gps"] for r in rows if r["side"] == side]
                if sel:
                    gps[side] = float(np.mean(sel))
            overall = gps_mod.session_overall_gps(rows)
            gps["overall"] = overall.get(session_name)
            gps["gvs"] = {
                side: {v: float(np.mean([r["gvs"][v] for r in rows if r["side"] == side])) for v in rows[0]["gvs"]}
                for side in ("r", "l")
                if any(r["side"] == side for r in rows)
            }
            out["gps"] = gps
    return out


def truth_metrics(trajectory: Trajectory, truth: Any, *, skip_s: float) -> dict:
    """Per-DoF RMSD and CC against the session truth (cm, deg), Table I's rows, and the
    measured coverage of the covariance's 95 % bands when the trajectory has one.

    The estimate is on the camera clock and a simulated truth on the IMU clock: the
    truth is compared at its times on the camera clock (``truth.times_on_camera_clock``).
    """
    from gaitsam.gait.coverage import band_coverage
    from gaitsam.gait.metrics import joint_errors, paper_table_rows

    t_ref = truth.times_on_camera_clock()
    errors = joint_errors(trajectory.t, trajectory.q, t_ref, truth.q, skip_s=skip_s)
    out = {"skip_s": skip_s, "joint_errors": errors, "table_i_rows": paper_table_rows(errors)}
    std = trajectory.q_std()
    if std is not None and np.isfinite(std).any():
        out["band_coverage"] = band_coverage(trajectory.t, trajectory.q, std, t_ref, truth.q, skip_s=skip_s)
    return out


STRIDE_MATCH_TOLERANCE_S = 0.2
"""Two strides are the same stride when both their heel strikes are this close (s)."""


def stride_errors(estimated: list[dict] | None, reference: list[dict] | None) -> dict | None:
    """Stride-length RMSD/NRMSD of the estimate's strides matched to the truth's (Table II).

    A stride of the estimate is matched to the truth's stride of the same side whose
    two heel strikes are both within :data:`STRIDE_MATCH_TOLERANCE_S`; strides
    without a match (missed or spurious events) are counted, not compared.
    """
    from gaitsam.gait.metrics import stride_length_errors

    if not estimated or not reference:
        return None
    out = {}
    for side in ("r", "l"):
        est = [r for r in estimated if r.get("side") == side and np.isfinite(r.get("stride_length_m", np.nan))]
        ref = [r for r in reference if r.get("side") == side and np.isfinite(r.get("stride_length_m", np.nan))]
        if not est or not ref:
            continue
        starts = np.array([r["heel_strike_s"] for r in ref])
        ends = np.array([r["next_heel_strike_s"] for r in ref])
        pairs = []
        for r in est:
            gap = np.maximum(np.abs(starts - r["heel_strike_s"]), np.abs(ends - r["next_heel_strike_s"]))
            k = int(np.argmin(gap))
            if gap[k] <= STRIDE_MATCH_TOLERANCE_S:
                pairs.append((r["stride_length_m"], ref[k]["stride_length_m"]))
        entry: dict[str, Any] = {"n_estimated": len(est), "n_reference": len(ref), "n_matched": len(pairs)}
        if pairs:
            e, g = np.array(pairs).T
            entry.update(stride_length_errors(e, g))
        else:
            entry["n_strides"] = 0
        out[side] = entry
    return out or None
