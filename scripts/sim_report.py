"""Summarise a simulated session: what an estimator will face, measured against the truth.

Usage::

    python scripts/sim_report.py --preset paper2021 --duration 60 --seed 1
    python scripts/sim_report.py --session path/to/simulated_session

Writes ``scripts/results/sim_report_<name>.json`` (or ``--out``) and prints a short
table.  It reports:

- marker visibility per unit and role (share of camera frames, all cameras pooled)
  over the gait cycle of that unit's foot (the right heel's cycle for the sacrum),
  in 10 % bins, and right after toe-off; ``any_camera``: some marker of the unit
  seen by some camera (what a fusing estimator has):
  does the heel marker vanish after toe-off, as the paper reports?
- IMU errors per unit: the empirical white-noise std, the total error of the
  calibrated stream against the true signal, and the *model residual* — measured
  minus the rigid-body prediction of the calibrated subject at the true q (what a
  perfect tracker would be left with: noise, bias, soft-tissue artefact and
  calibration errors), to set against the paper's tracking residuals of
  0.017 m/s² and 0.029 rad/s;
- marker pose errors against the true marker poses (flipped rows excluded), the
  flip rate (the reported pose is the mirrored IPPE solution) and the rate of flips
  whose marker normal is more than 10° off;
- raw marker-derived stride lengths against the true ones (paper: 2.6 cm RMSD).
  Raw unit positions are the central marker, or a side marker carried to the
  central frame through the calibrated bracelet transform, averaged over the
  cameras on a 60 Hz grid (documented resampling, for this report only).  Heel
  strikes are Zeni's (``gaitsam.gait.events``) on each data set, and stride
  lengths follow Supakkul 2017's treadmill formula with the session's belt speed
  (as ``gaitsam.gait.strides``);
- the stride-time CV of the true motion and the stance-heel velocity against the
  belt speed;
- the Gait Deviation Index of the true kinematics (``gaitsam.gait`` with the shipped
  basis, Fukuchi 2018 controls: a healthy simulated walker should score near 100),
  per side over the session's strides.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from gaitsam.conventions import MARKER_ROLES, RAD2DEG, UNIT_NAMES, quat_to_matrix
from gaitsam.gait.events import detect_gait_events, forward_axis_vector
from gaitsam.io.atomic import atomic_write_text
from gaitsam.model import LowerLimbModel
from gaitsam.session import Session
from gaitsam.sim import simulate_session, true_marker_poses

RESULTS = Path(__file__).resolve().parent / "results"
BINS = 10
MATCH_S = 0.15
"""Raw and true heel strikes closer than this (s) mark the same stride."""
AFTER_TOE_OFF = 0.10
"""Fraction of the gait cycle right after toe-off examined for heel-marker loss."""


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else float("nan")


def true_events(session: Session):
    """Zeni events of the true heel, toe and sacrum points at the truth times."""
    model = LowerLimbModel(session.truth.subject)
    t, Q = session.truth.t, session.truth.q
    sacrum = model.point_positions_batch(Q, "sacrum")
    heels = {s: model.point_positions_batch(Q, f"heel_{s}") for s in ("r", "l")}
    toes = {s: model.point_positions_batch(Q, f"toe_{s}") for s in ("r", "l")}
    events = detect_gait_events(t, heels, sacrum, toes, progression=forward_axis_vector())
    return events, heels, sacrum


def _cycle_fraction(times: np.ndarray, strikes: np.ndarray) -> np.ndarray:
    """Fraction (0–1) of the gait cycle at each time, NaN outside complete cycles."""
    k = np.searchsorted(strikes, times, side="right") - 1
    ok = (k >= 0) & (k < strikes.size - 1)
    out = np.full(times.size, np.nan)
    out[ok] = (times[ok] - strikes[k[ok]]) / (strikes[k[ok] + 1] - strikes[k[ok]])
    return out


def visibility(session: Session, events) -> dict:
    """Share of camera frames in which each marker is seen (all cameras' frames pooled),
    per 10 % of the cycle; ``any`` is any marker of the unit, by that camera."""
    obs = session.markers
    sensors = session.truth.sensors
    # All captured frames of all cameras, on the IMU clock (their true capture times).
    out: dict = {}
    frames_t = {cam: sensors[f"camera__{cam}__t_true"] for cam in obs.camera_names()}
    frames_id = {cam: sensors[f"camera__{cam}__frame"] for cam in obs.camera_names()}
    for unit in UNIT_NAMES:
        side = "l" if unit == "heel_l" else "r"
        strikes = events.heel_strikes[side]
        toe_offs = events.toe_offs[side]
        to_fraction = np.nanmedian(_cycle_fraction(toe_offs, strikes)) if toe_offs.size else np.nan
        entry = {"toe_off_percent": float(100 * to_fraction)}
        for role in [*MARKER_ROLES, "any"]:
            seen_frac, all_frac = [], []
            for cam in frames_t:
                rows = (obs.camera == cam) & (obs.unit == unit)
                if role != "any":
                    rows &= obs.role == role
                seen = np.isin(frames_id[cam], obs.frame[rows])
                frac = _cycle_fraction(frames_t[cam], strikes)
                all_frac.append(frac)
                seen_frac.append(np.where(seen, frac, np.nan))
            all_frac, seen_frac = np.concatenate(all_frac), np.concatenate(seen_frac)
            total = np.histogram(all_frac[np.isfinite(all_frac)], bins=BINS, range=(0, 1))[0]
            hit = np.histogram(seen_frac[np.isfinite(seen_frac)], bins=BINS, range=(0, 1))[0]
            per_bin = np.where(total > 0, hit / np.maximum(total, 1), np.nan)
            window = (all_frac >= to_fraction) & (all_frac < to_fraction + AFTER_TOE_OFF)
            seen_window = (seen_frac >= to_fraction) & (seen_frac < to_fraction + AFTER_TOE_OFF)
            entry[role] = {
                "overall": float(np.isfinite(seen_frac).sum() / max(np.isfinite(all_frac).sum(), 1)),
                "per_10_percent_of_cycle": [round(float(x), 3) for x in per_bin],
                "after_toe_off": float(seen_window.sum() / max(window.sum(), 1)),
            }
        entry["any_camera"] = _any_camera_visibility(session, unit, strikes, to_fraction)
        out[unit] = entry
    return out


def _any_camera_visibility(session: Session, unit: str, strikes: np.ndarray, to_fraction: float) -> dict:
    """Share of the first camera's frames in which *some* camera saw *some* marker of the
    unit within half a frame period: what an estimator fusing all cameras has."""
    obs = session.markers
    sensors = session.truth.sensors
    cams = obs.camera_names()
    reference = sensors[f"camera__{cams[0]}__t_true"]
    half = 0.5 * float(np.median(np.diff(reference)))
    seen_t = np.sort(sensors["markers__t_true"][obs.unit == unit])
    if seen_t.size == 0:
        seen = np.zeros(reference.size, dtype=bool)
    else:
        k = np.clip(np.searchsorted(seen_t, reference), 1, seen_t.size - 1)
        nearest = np.minimum(np.abs(seen_t[k] - reference), np.abs(seen_t[k - 1] - reference))
        seen = nearest <= half
    frac = _cycle_fraction(reference, strikes)
    ok = np.isfinite(frac)
    total = np.histogram(frac[ok], bins=BINS, range=(0, 1))[0]
    hit = np.histogram(frac[ok & seen], bins=BINS, range=(0, 1))[0]
    window = ok & (frac >= to_fraction) & (frac < to_fraction + AFTER_TOE_OFF)
    return {
        "overall": float(seen[ok].mean()) if ok.any() else float("nan"),
        "per_10_percent_of_cycle": [
            round(float(x), 3) for x in np.where(total > 0, hit / np.maximum(total, 1), np.nan)
        ],
        "after_toe_off": float(seen[window].mean()) if window.any() else float("nan"),
    }


def _predictions(model: LowerLimbModel, truth, unit: str) -> tuple[np.ndarray, np.ndarray]:
    v, a = truth.sensors["v"], truth.sensors["a"]
    pred = [model.imu_measurements(truth.q[k], v[k], a[k], unit) for k in range(truth.t.size)]
    return np.array([p[1] for p in pred]), np.array([p[0] for p in pred])


def imu_errors(session: Session) -> dict:
    """IMU error figures per unit.

    ``rigid_model_residual``: measured minus Eq. 1 of the *true* subject at the true q
    (white noise, bias drift, intrinsic-calibration residuals and the soft-tissue
    artefact: what no rigid model can explain).  ``calibrated_model_residual``: the
    same with the calibrated subject, adding the sensor-to-segment errors that an
    estimator partly absorbs into q.  Both with the per-axis mean removed (a bias is
    estimated by every method).
    """
    truth = session.truth
    true_model = LowerLimbModel(truth.subject)
    calibrated_model = LowerLimbModel(session.subject)
    out = {}
    for unit in UNIT_NAMES:
        stream = session.imu[unit]
        rigid = dict(zip(("acc", "gyro"), _predictions(true_model, truth, unit)))
        calibrated = dict(zip(("acc", "gyro"), _predictions(calibrated_model, truth, unit)))
        entry = {}
        for label, measured in (("acc", stream.acc), ("gyro", stream.gyro)):
            error = measured - truth.sensors[f"{unit}__{label}"]
            r_rigid = measured - rigid[label]
            r_cal = measured - calibrated[label]
            entry[label] = {
                "white_noise_std": float(np.std(truth.sensors[f"{unit}__{label}_white_noise"])),
                "error_rms": _rms(error),
                "error_std_after_mean_removed": _rms(error - error.mean(axis=0)),
                "rigid_model_residual_rms": _rms(r_rigid - r_rigid.mean(axis=0)),
                "calibrated_model_residual_rms": _rms(r_cal - r_cal.mean(axis=0)),
                "saturated_fraction": float(np.mean(truth.sensors[f"{unit}__{label}_saturated"])),
            }
        out[unit] = entry
    out["units"] = {"acc": "m/s^2", "gyro": "rad/s"}
    return out


def marker_errors(session: Session) -> dict:
    obs = session.markers
    W_true = true_marker_poses(session)
    flipped = session.truth.sensors["markers__flipped"]
    out = {}
    for unit in UNIT_NAMES:
        rows = (obs.unit == unit) & ~flipped
        dp = obs.position[rows] - W_true[rows, :3, 3]
        R = quat_to_matrix(obs.quaternion[rows])
        dR = np.einsum("nji,njk->nik", W_true[rows, :3, :3], R)
        angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
        mine = obs.unit == unit
        normal_error = np.arccos(
            np.clip(np.sum(obs.poses()[mine][:, :3, 2] * W_true[mine][:, :3, 2], axis=1), -1.0, 1.0)
        )
        out[unit] = {
            "rows": int(np.sum(obs.unit == unit)),
            "flip_rate_over_10_deg": float(np.mean(flipped[mine] & (normal_error > np.deg2rad(10.0))))
            if np.any(mine)
            else float("nan"),
            "position_error_rms_m": [_rms(dp[:, k]) for k in range(3)],
            "rotation_error_rms_deg": _rms(angle) * RAD2DEG,
            "flip_rate": float(np.mean(flipped[obs.unit == unit])) if np.any(obs.unit == unit) else float("nan"),
        }
    return out


def raw_unit_positions(session: Session, unit: str, t_grid: np.ndarray) -> np.ndarray:
    """The unit (central marker) position from raw marker rows, on ``t_grid`` (IMU clock)."""
    obs = session.markers.for_unit(unit)
    placement = session.subject.units[unit]
    W = obs.poses()
    central = np.empty((len(obs), 3))
    for role in MARKER_ROLES:
        rows = obs.role == role
        # The c2 route (the paper's): a side marker stands for the central one through the bracelet.
        central[rows] = (W[rows] @ np.linalg.inv(placement.unit_T_marker(role)))[:, :3, 3]
    t = obs.t - (session.imu_to_camera_offset or 0.0)
    half = 0.5 * (t_grid[1] - t_grid[0])
    idx = np.searchsorted(t_grid - half, t, side="right") - 1
    ok = (idx >= 0) & (idx < t_grid.size)
    out = np.full((t_grid.size, 3), np.nan)
    sums = np.zeros((t_grid.size, 3))
    counts = np.zeros(t_grid.size)
    np.add.at(sums, idx[ok], central[ok])
    np.add.at(counts, idx[ok], 1)
    seen = counts > 0
    out[seen] = sums[seen] / counts[seen, None]
    return out


def _treadmill_strides(t: np.ndarray, heel: np.ndarray, strikes: np.ndarray, belt: float) -> list[tuple]:
    """(start, end, length) of each stride between consecutive heel strikes, by Supakkul's
    treadmill formula ``v_belt · T + Δx_heel`` (as :func:`gaitsam.gait.strides.measure_strides`);
    toe-offs are not needed, so strides whose toe-off fell in a marker gap still count."""
    out = []
    x = np.interp  # heel forward position at the event times (R0 X is the belt direction)
    for a, b in itertools.pairwise(strikes):
        if 0.6 < b - a < 2.5:
            out.append((a, b, belt * (b - a) + x(b, t, heel[:, 0]) - x(a, t, heel[:, 0])))
    return out


def stride_lengths(session: Session, events, heels, sacrum) -> dict:
    d = forward_axis_vector()
    truth_t = session.truth.t
    belt = session.belt_speed
    # Raw: heel and sacrum units from markers on a 60 Hz grid.
    t_grid = np.arange(truth_t[0], truth_t[-1], 1.0 / 60.0)
    raw_heels = {s: raw_unit_positions(session, f"heel_{s}", t_grid) for s in ("r", "l")}
    raw_sacrum = raw_unit_positions(session, "sacrum", t_grid)
    raw_events = detect_gait_events(t_grid, raw_heels, raw_sacrum, progression=d)
    out = {}
    for side in ("r", "l"):
        ts = _treadmill_strides(truth_t, heels[side], events.heel_strikes[side], belt)
        rs = _treadmill_strides(t_grid, _fill(t_grid, raw_heels[side]), raw_events.heel_strikes[side], belt)
        pairs = []
        for a, b, length in ts:
            if not rs:
                break
            # The same stride: both heel strikes found within MATCH_S in the raw data
            # (a stride whose raw events were missed or merged is not compared).
            ra, rb, raw_length = min(rs, key=lambda r: abs(r[0] - a))
            if abs(ra - a) < MATCH_S and abs(rb - b) < MATCH_S:
                pairs.append((length, raw_length))
        pairs = np.asarray(pairs)
        times = np.array([b - a for a, b, _ in ts])
        entry = {
            "true_strides": len(ts),
            "matched_strides": len(pairs),
            "true_stride_length_mean_m": float(np.mean([x[2] for x in ts])) if ts else float("nan"),
            "true_stride_time_cv": float(np.std(times) / np.mean(times)) if ts else float("nan"),
        }
        if len(pairs):
            err = pairs[:, 1] - pairs[:, 0]
            entry["raw_marker_rmsd_m"] = _rms(err)
            entry["raw_marker_nrmsd_percent"] = 100 * _rms(err) / float(np.mean(pairs[:, 0]))
            entry["raw_marker_bias_m"] = float(err.mean())
        out[side] = entry
    out["belt_speed"] = belt
    return out


def _fill(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    out = p.copy()
    for k in range(3):
        ok = np.isfinite(p[:, k])
        out[:, k] = np.interp(t, t[ok], p[ok, k])
    return out


def stance_heel_speed(session: Session, events, heels) -> dict:
    """Forward heel velocity in mid-stance (20–80 % of stance) against −belt speed."""
    t = session.truth.t
    out = {}
    for side in ("r", "l"):
        v = np.gradient(heels[side][:, 0], t)
        sel = np.zeros(t.size, dtype=bool)
        for hs in events.heel_strikes[side]:
            later = events.toe_offs[side][events.toe_offs[side] > hs]
            if later.size:
                to = later[0]
                sel |= (t >= hs + 0.2 * (to - hs)) & (t <= hs + 0.8 * (to - hs))
        out[side] = {"mean_m_s": float(v[sel].mean()), "std_m_s": float(v[sel].std())}
    out["minus_belt_speed_m_s"] = -float(session.belt_speed)
    return out


def timing(session: Session) -> dict:
    out = {}
    for cam in session.markers.camera_names():
        frames = session.truth.sensors[f"camera__{cam}__frame"]
        t_true = session.truth.sensors[f"camera__{cam}__t_true"]
        rows = session.markers.camera == cam
        rec = dict(zip(session.markers.frame[rows].tolist(), session.markers.t[rows].tolist()))
        offset = float(session.truth.sensors["imu_to_camera_offset"])
        drift = 1e-6 * float(session.truth.sensors.get("clock_drift_ppm", 0.0))
        jitter = [rec[f] - tt * (1 + drift) - offset for f, tt in zip(frames, t_true) if f in rec]
        expected = int(frames.max()) + 1 if frames.size else 0
        out[cam] = {
            "dropped_fraction": float(1 - frames.size / max(expected, 1)),
            "timestamp_jitter_std_s": float(np.std(jitter)) if jitter else float("nan"),
        }
    out["imu_to_camera_offset_true_s"] = float(session.truth.sensors["imu_to_camera_offset"])
    out["imu_to_camera_offset_reported_s"] = session.imu_to_camera_offset
    out["clock_drift_ppm"] = float(session.truth.sensors.get("clock_drift_ppm", 0.0))
    return out


def truth_gdi(session: Session) -> dict:
    """GDI of the true kinematics per side (mean, min, max over the strides)."""
    from gaitsam.gait.analysis import analyse_coordinates

    model = LowerLimbModel(session.truth.subject)
    result = analyse_coordinates(
        session.truth.t, session.truth.q, model=model, session=session.name, belt_speed=session.belt_speed
    )
    out: dict = {"notes": list(result.notes)}
    for side in ("r", "l"):
        g = np.array([v for k, v in result.gdi.items() if k[1] == side])
        out[side] = (
            {"mean": float(g.mean()), "min": float(g.min()), "max": float(g.max()), "strides": int(g.size)}
            if g.size
            else {"mean": float("nan"), "strides": 0}
        )
    return out


def summarise(session: Session) -> dict:
    """Every figure of the report for one simulated session."""
    if session.truth is None:
        raise ValueError(f"session {session.name!r} has no truth: sim_report needs a simulated session")
    events, heels, sacrum = true_events(session)
    return {
        "session": session.name,
        "metadata": {k: v for k, v in session.metadata.items() if k not in ("created",)},
        "visibility": visibility(session, events),
        "imu": imu_errors(session),
        "markers": marker_errors(session),
        "strides": stride_lengths(session, events, heels, sacrum),
        "stance_heel_velocity": stance_heel_speed(session, events, heels),
        "timing": timing(session),
        "truth_gdi": truth_gdi(session),
    }


def print_summary(report: dict) -> None:
    print(f"session {report['session']}")
    print("visibility per camera frame (mean over cameras) per 10 % of the foot's cycle; toe-off at the given %:")
    for unit, entry in report["visibility"].items():
        print(f"  {unit:7s} toe-off {entry['toe_off_percent']:5.1f} %")
        for role in [*MARKER_ROLES, "any", "any_camera"]:
            e = entry[role]
            bins = " ".join(f"{x:4.2f}" for x in e["per_10_percent_of_cycle"])
            print(f"    {role:10s} {e['overall']:5.3f}  after TO {e['after_toe_off']:5.3f}  [{bins}]")
    print("IMU (calibrated stream): white noise std / rigid-model residual / calibrated-model residual")
    for unit in UNIT_NAMES:
        e = report["imu"][unit]
        acc, gyro = e["acc"], e["gyro"]
        print(
            f"  {unit:7s} acc {acc['white_noise_std']:.4f} / {acc['rigid_model_residual_rms']:.4f} / "
            f"{acc['calibrated_model_residual_rms']:.4f} m/s²   gyro {gyro['white_noise_std']:.5f} / "
            f"{gyro['rigid_model_residual_rms']:.4f} / {gyro['calibrated_model_residual_rms']:.4f} rad/s"
        )
    for side in ("r", "l"):
        e = report["strides"][side]
        print(
            f"  stride length {side}: true mean {e['true_stride_length_mean_m']:.3f} m, stride time CV "
            f"{100 * e['true_stride_time_cv']:.2f} %, raw-marker RMSD {100 * e.get('raw_marker_rmsd_m', np.nan):.2f} cm "
            f"({e['matched_strides']} strides)"
        )
    g = report["truth_gdi"]
    print(f"  GDI of the true kinematics: right {g['r']['mean']:.1f}, left {g['l']['mean']:.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--session", type=Path, help="a simulated session folder (else one is generated)")
    parser.add_argument("--preset", default="paper2021")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, help="JSON output (default scripts/results/sim_report_<name>.json)")
    args = parser.parse_args(argv)
    if args.session is not None:
        session = Session.load(args.session)
    else:
        session = simulate_session(args.preset, duration=args.duration, seed=args.seed)
    report = summarise(session)
    out = args.out or RESULTS / f"sim_report_{session.name}.json"
    atomic_write_text(out, json.dumps(report, indent=2, default=_json_default) + "\n")
    print_summary(report)
    print(f"wrote {out}")
    return 0


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


if __name__ == "__main__":
    sys.exit(main())
