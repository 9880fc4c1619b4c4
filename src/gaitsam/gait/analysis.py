"""One trial through the whole gait-analysis chain.

Joint coordinates (a :class:`~gaitsam.trajectory.Trajectory` or a ``.mot``) or
real markers (C3D) → heel/toe/pelvis trajectories → Zeni events → strides and
spatio-temporal parameters → cycle-normalised gait variables → GDI and GPS.

For joint coordinates the landmark trajectories come from the model's forward
kinematics (:meth:`gaitsam.model.LowerLimbModel.point_positions_batch`): heel and
toe landmarks, and the sacrum unit as the pelvis point.  For C3D files the
markers are used directly, and the GDI/GPS use the Plug-in-Gait angles stored in
the file when it has them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.conventions import ROTATION_INDICES, UP_AXIS
from gaitsam.gait.events import GaitEvents, ZeniEventDetector, events_of
from gaitsam.gait.gdi import GdiBasis
from gaitsam.gait.gps import NormativeData, load_schwartz2008, score_strides, session_overall_gps
from gaitsam.gait.markers import MarkerTrial, foot_markers, pelvis_marker
from gaitsam.gait.normalise import CLINICAL_POINTS, normalise_cycle
from gaitsam.gait.stride_table import StrideKinematics, stride_table_csv
from gaitsam.gait.strides import (
    Stride,
    StrideError,
    estimate_belt_speed,
    measure_strides,
    spatiotemporal_summary,
    strides_to_csv,
)
from gaitsam.gait.variables import (
    GAIT_VARIABLES,
    SCHWARTZ_KEYS,
    foot_progression_angle,
    gait_variables_from_coordinates,
)
from gaitsam.io.atomic import atomic_directory, only_files

SIDES = ("r", "l")


@dataclass
class GaitAnalysis:
    """Everything one trial gives; ``notes`` says what could not be computed and why."""

    session: str
    events: GaitEvents
    strides: list[Stride]
    summary: dict
    kinematics: list[StrideKinematics]
    gdi: dict[tuple[str, str, str], float]
    gps: list[dict]
    overall_gps: dict[str, float]
    belt_speed: float | None
    notes: list[str] = field(default_factory=list)
    sources: dict[str, str] = field(default_factory=dict)


def _events_from_positions(
    t: np.ndarray,
    heels: dict[str, np.ndarray],
    toes: dict[str, np.ndarray | None],
    pelvis: np.ndarray,
    up_axis: int,
    detector_options: dict,
    belt_speed: float | None,
) -> tuple[GaitEvents, dict[str, ZeniEventDetector]]:
    detectors = {
        side: ZeniEventDetector(up_axis=up_axis, **detector_options).detect(
            t, heels[side], pelvis, toes.get(side), belt_speed=belt_speed
        )
        for side in SIDES
        if side in heels
    }
    return events_of(detectors), detectors


def _spatiotemporal(
    t, heels, events, detectors, belt_speed, up_axis, notes
) -> tuple[list[Stride], dict, float | None, np.ndarray]:
    directions = events.directions
    if not events.overground and belt_speed is None:
        speeds = []
        for side, det in detectors.items():
            try:
                speeds.append(estimate_belt_speed(t, heels[side], det.heel_strikes_, det.toe_offs_, directions[0]))
            except StrideError as e:
                notes.append(f"belt speed from the {side} heel: {e}")
        if speeds:
            belt_speed = float(np.mean(speeds))
            notes.append(f"treadmill: belt speed estimated from stance heel velocity, {belt_speed:.3f} m/s")
        else:
            notes.append("treadmill: no belt speed (give --belt-speed); stride lengths not computed")
    strides: list[Stride] = []
    summary: dict = {}
    try:
        strides = measure_strides(t, heels, events, directions, belt_speed=belt_speed, up_axis=up_axis)
        summary = spatiotemporal_summary(strides, belt_speed=belt_speed)
    except StrideError as e:
        notes.append(f"spatio-temporal parameters: {e}")
    return strides, summary, belt_speed, directions


def _scores(session, kinematics, basis, normative, notes) -> tuple[dict, list[dict], dict]:
    gdi: dict = {}
    gps: list[dict] = []
    overall: dict = {}
    if not kinematics:
        notes.append("GDI/GPS: no accepted stride with all 9 gait variables")
        return gdi, gps, overall
    try:
        basis = basis if basis is not None else GdiBasis.load()
        scores = basis.score(kinematics)
        gdi = {s.key: float(g) for s, g in zip(kinematics, scores)}
    except (ValueError, FileNotFoundError) as e:
        notes.append(f"GDI: {e}")
    try:
        normative = normative if normative is not None else load_schwartz2008()
        gps = score_strides(kinematics, normative)
        overall = session_overall_gps(gps)
    except (ValueError, FileNotFoundError) as e:
        notes.append(f"GPS: {e}")
    return gdi, gps, overall


def analyse_coordinates(
    t: np.ndarray,
    q: np.ndarray,
    *,
    model=None,
    session: str = "trial",
    belt_speed: float | None = None,
    basis: GdiBasis | None = None,
    normative: NormativeData | None = None,
    detector_options: dict | None = None,
) -> GaitAnalysis:
    """Gait analysis of joint coordinates ``q`` (N, 18; gaitsam order, SI).

    ``model`` is a :class:`~gaitsam.model.LowerLimbModel` (default subject when omitted).
    """
    if model is None:
        from gaitsam.model import LowerLimbModel

        model = LowerLimbModel()
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if not np.all(np.isfinite(q)):
        raise ValueError("joint coordinates contain NaN; gait analysis needs all 18 coordinates at every sample")
    peak = float(np.max(np.abs(q[:, ROTATION_INDICES])))
    if peak > 2.0 * np.pi:
        raise ValueError(
            f"joint angles reach {peak:.1f}, which looks like degrees; trajectories hold radians "
            "(convert with gaitsam.conventions.coordinates_from_degrees)"
        )
    notes: list[str] = []
    heels = {s: model.point_positions_batch(q, f"heel_{s}") for s in SIDES}
    toes = {s: model.point_positions_batch(q, f"toe_{s}") for s in SIDES}
    sacrum = model.point_positions_batch(q, "sacrum")
    events, detectors = _events_from_positions(t, heels, toes, sacrum, UP_AXIS, detector_options or {}, belt_speed)
    notes.extend(events.notes)
    strides, summary, belt_speed, directions = _spatiotemporal(t, heels, events, detectors, belt_speed, UP_AXIS, notes)
    kinematics = []
    for side in SIDES:
        fpa = foot_progression_angle(heels[side], toes[side], directions, side)
        variables = gait_variables_from_coordinates(q, side, fpa)
        signal = np.column_stack([variables[v] for v in GAIT_VARIABLES])
        for k, (a, b) in enumerate(events.strides[side]):
            cyc = normalise_cycle(t, signal, a, b, CLINICAL_POINTS)
            kinematics.append(
                StrideKinematics(session, side, str(k), {v: cyc[:, i] for i, v in enumerate(GAIT_VARIABLES)})
            )
    gdi, gps, overall = _scores(session, kinematics, basis, normative, notes)
    return GaitAnalysis(
        session,
        events,
        strides,
        summary,
        kinematics,
        gdi,
        gps,
        overall,
        belt_speed,
        notes,
        {"heel": "model heel landmark", "toe": "model toe landmark", "pelvis": "model sacrum unit"},
    )


def analyse_markers(
    trial: MarkerTrial,
    *,
    session: str = "trial",
    belt_speed: float | None = None,
    basis: GdiBasis | None = None,
    normative: NormativeData | None = None,
    detector_options: dict | None = None,
) -> GaitAnalysis:
    """Gait analysis of a marker trial (e.g. from :func:`gaitsam.gait.markers.read_c3d_markers`)."""
    notes: list[str] = []
    pelvis, pelvis_what = pelvis_marker(trial)
    heels, toes, sources = {}, {}, {"pelvis": pelvis_what}
    for side in SIDES:
        heels[side], toes[side], sources[f"heel_{side}"] = foot_markers(trial, side)
    t = trial.t
    events, detectors = _events_from_positions(
        t, heels, toes, pelvis, trial.up_axis, detector_options or {}, belt_speed
    )
    notes.extend(events.notes)
    strides, summary, belt_speed, _ = _spatiotemporal(t, heels, events, detectors, belt_speed, trial.up_axis, notes)
    kinematics = []
    axes = {"X": 0, "Y": 1, "Z": 2}
    for side in SIDES:
        prefix = side.upper()
        needed = {f"{prefix}{var}" for var, _ in SCHWARTZ_KEYS.values()}
        if not needed <= set(trial.angles):
            notes.append(f"GDI/GPS ({side}): the file has no Plug-in-Gait angles {sorted(needed - set(trial.angles))}")
            continue
        signal = np.column_stack(
            [trial.angles[f"{prefix}{var}"][:, axes[ax]] for var, ax in (SCHWARTZ_KEYS[v] for v in GAIT_VARIABLES)]
        )
        ok = np.all(np.isfinite(signal), axis=1)
        for k, (a, b) in enumerate(events.strides[side]):
            inside = (t >= a) & (t <= b)
            if not ok[inside].all():
                notes.append(f"GDI/GPS: stride {side}{k} has gaps in the stored angles; skipped")
                continue
            cyc = normalise_cycle(t, signal, a, b, CLINICAL_POINTS)
            kinematics.append(
                StrideKinematics(session, side, str(k), {v: cyc[:, i] for i, v in enumerate(GAIT_VARIABLES)})
            )
    gdi, gps, overall = _scores(session, kinematics, basis, normative, notes)
    sources["source"] = trial.source
    return GaitAnalysis(session, events, strides, summary, kinematics, gdi, gps, overall, belt_speed, notes, sources)


def _events_json(events: GaitEvents) -> dict:
    return {
        "overground": events.overground,
        "heel_strikes_s": {s: v.tolist() for s, v in events.heel_strikes.items()},
        "toe_offs_s": {s: v.tolist() for s, v in events.toe_offs.items()},
        "strides_s": {s: [list(p) for p in v] for s, v in events.strides.items()},
        "rejected": {s: [asdict(r) for r in v] for s, v in events.rejected.items()},
    }


ANALYSIS_FILES = ("strides.csv", "spatiotemporal.json", "kinematics.csv", "gdi.csv", "gps.json")
"""What :func:`write_analysis` writes; an existing folder holding anything else is never replaced."""


def write_analysis(result: GaitAnalysis, out_dir: str | Path) -> Path:
    """Write a trial's results atomically into ``out_dir``.

    Files: ``strides.csv`` (one row per stride), ``spatiotemporal.json`` (summary,
    events, rejected strides, notes), ``kinematics.csv`` (cycle-normalised gait
    variables in the stride-table layout), ``gdi.csv`` and ``gps.json``.
    """
    with atomic_directory(out_dir, replaceable=only_files(ANALYSIS_FILES)) as tmp:
        (tmp / "strides.csv").write_text(strides_to_csv(result.strides))
        doc = {
            "session": result.session,
            "summary": result.summary,
            "belt_speed_m_per_s": result.belt_speed,
            "events": _events_json(result.events),
            "sources": result.sources,
            "notes": result.notes,
            "stride_length_method": (
                "overground: horizontal heel displacement between heel strikes"
                if result.events.overground
                else "treadmill (Supakkul 2017): v_belt * T_stride + heel displacement between strikes"
            ),
        }
        (tmp / "spatiotemporal.json").write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
        (tmp / "kinematics.csv").write_text(stride_table_csv(result.kinematics))
        lines = ["SessionID,Side,StrideID,GDI"]
        lines += [f"{k[0]},{k[1].upper()},{k[2]},{g:.3f}" for k, g in result.gdi.items()]
        (tmp / "gdi.csv").write_text("\n".join(lines) + "\n")
        gps_doc = {"strides": result.gps, "overall_gps_deg": result.overall_gps}
        (tmp / "gps.json").write_text(json.dumps(gps_doc, indent=2, default=_json_default) + "\n")
    return Path(out_dir)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")
