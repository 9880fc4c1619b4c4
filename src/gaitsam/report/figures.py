"""Figures of the paper and of a clinical gait report, drawn from results folders (matplotlib).

Each function returns a :class:`matplotlib.figure.Figure` (or None when its data are
absent) and draws nothing during estimation (docs/architecture.md: ``report`` reads results).
:func:`save_figure` writes it as PNG and SVG.

- :func:`inputs_vs_tracked`: measured IMU signals and marker positions against what
  the estimate predicts through the model (Mallat et al. 2021, Fig. 6);
- :func:`pelvis_vs_reference` (Fig. 7) and :func:`legs_vs_reference` (Fig. 8):
  coordinates of each method against the reference over time;
- :func:`fourier_coefficients` (Fig. 9): EKF-FS Fourier coefficients;
- :func:`rmsd_vs_harmonics` (Fig. 5): RMSD of a Fourier fit against N_H;
- :func:`kinematics_grid`: the clinical 3 × 3 grid over 0–100 % of the gait cycle,
  left red and right blue, Schwartz 2008 normative band, toe-off marked, and
  per-angle uncertainty bands from the estimator's covariance;
- :func:`marker_visibility`: share of strides in which each marker is seen, over
  the gait cycle.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from gaitsam.conventions import (
    CLINICAL_SIGN,
    COORDINATE_INDEX,
    LEG_JOINT_NAMES,
    MARKER_ROLES,
    RAD2DEG,
    UNIT_NAMES,
    coordinates_to_display,
    is_angular,
)
from gaitsam.series import design_matrix

SIDE_COLOURS = {"l": "#d62728", "r": "#1f77b4"}  # clinical convention: left red, right blue
SIDE_NAMES = {"l": "left", "r": "right"}
METHOD_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")
NORMATIVE_COLOUR = "#bbbbbb"

GRID_PANELS: tuple[tuple[str, str], ...] = (
    ("pelvis_tilt", "Pelvic tilt (ant +)"),
    ("pelvis_obliquity", "Pelvic obliquity (up +)"),
    ("pelvis_rotation", "Pelvic rotation (int +)"),
    ("hip_flexion", "Hip flexion"),
    ("hip_adduction", "Hip adduction"),
    ("hip_rotation", "Hip rotation (int +)"),
    ("knee_flexion", "Knee flexion"),
    ("ankle_dorsiflexion", "Ankle dorsiflexion"),
    ("foot_progression", "Foot progression (int +)"),
)
"""The clinical grid's panels: the 9 GDI/GPS variables of :mod:`gaitsam.gait.variables`."""

_VARIABLE_COORDINATE = {
    "pelvis_tilt": "pelvis_tilt",
    "pelvis_obliquity": "pelvis_list",
    "pelvis_rotation": "pelvis_rotation",
    "hip_flexion": "hip_flexion_{s}",
    "hip_adduction": "hip_adduction_{s}",
    "hip_rotation": "hip_rotation_{s}",
    "knee_flexion": "knee_angle_{s}",
    "ankle_dorsiflexion": "ankle_angle_{s}",
}
"""The coordinate whose variance gives each grid variable's uncertainty (signs do not matter)."""


def save_figure(fig: Figure, folder: str | Path, stem: str, *, svg: bool = True) -> dict[str, Path]:
    """Write ``<stem>.png`` (150 dpi) and, unless ``svg`` is False, ``<stem>.svg``, atomically."""
    import io

    from gaitsam.io.atomic import atomic_write_bytes

    folder = Path(folder)
    out = {}
    formats = (("png", {"dpi": 150}), ("svg", {})) if svg else (("png", {"dpi": 150}),)
    for fmt, kwargs in formats:
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, bbox_inches="tight", **kwargs)
        out[fmt] = atomic_write_bytes(folder / f"{stem}.{fmt}", buf.getvalue())
    plt.close(fig)
    return out


def _title_and_legend(fig: Figure, title: str, handles: list, labels: list, ncol: int) -> None:
    """Title on top, legend under it, axes below both (0.6 inch reserved whatever the height)."""
    height = fig.get_size_inches()[1]
    fig.suptitle(title, y=1.0 - 0.08 / height, va="top", fontsize=11)
    fig.legend(
        handles,
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, 1.0 - 0.32 / height),
        ncol=ncol,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0, 1, 1.0 - 0.6 / height))


def _window(t: np.ndarray, start: float, length: float) -> np.ndarray:
    return (t >= start) & (t <= start + length)


# =========================================================================== Fig. 7 and 8
def _vs_reference(
    trajectories: dict[str, Any],
    truth: Any | None,
    panels: list[tuple[str, str]],
    shape: tuple[int, int],
    title: str,
    *,
    start: float | None,
    length: float,
) -> Figure:
    first = next(iter(trajectories.values()))
    t0 = float(first.t[0]) + 0.5 if start is None else start
    fig, axes = plt.subplots(*shape, figsize=(3.2 * shape[1], 1.9 * shape[0]), sharex=True, squeeze=False)
    for ax, (name, label) in zip(axes.flat, panels):
        j = COORDINATE_INDEX[name]
        unit = "deg" if is_angular(name) else "cm"
        if truth is not None:
            sel = _window(truth.t, t0, length)
            ax.plot(truth.t[sel], coordinates_to_display(truth.q[sel])[:, j], "k-", lw=1.6, label="reference")
        for k, (method, traj) in enumerate(trajectories.items()):
            sel = _window(traj.t, t0, length)
            ax.plot(
                traj.t[sel],
                coordinates_to_display(traj.q[sel])[:, j],
                "--",
                lw=1.1,
                color=METHOD_COLOURS[k % len(METHOD_COLOURS)],
                label=method,
            )
        ax.set_title(label, fontsize=9)
        ax.set_ylabel(unit, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    _title_and_legend(fig, title, handles, labels, len(labels))
    return fig


def pelvis_vs_reference(
    trajectories: dict[str, Any], truth: Any | None, *, start: float | None = None, length: float = 5.0
) -> Figure:
    """Pelvis translations (cm) and rotations (deg) of each method against the reference (paper Fig. 7)."""
    panels = [
        ("pelvis_tx", "θ2 pelvis X (forward)"),
        ("pelvis_ty", "θ1 pelvis Y (up)"),
        ("pelvis_tz", "θ3 pelvis Z (right)"),
        ("pelvis_tilt", "θ4 pelvis tilt"),
        ("pelvis_list", "θ5 pelvis list"),
        ("pelvis_rotation", "θ6 pelvis rotation"),
    ]
    return _vs_reference(
        trajectories, truth, panels, (2, 3), "Pelvis against the reference (Fig. 7)", start=start, length=length
    )


def legs_vs_reference(
    trajectories: dict[str, Any], truth: Any | None, *, start: float | None = None, length: float = 5.0
) -> Figure:
    """The 12 leg coordinates (deg, OpenSim signs) against the reference (paper Fig. 8)."""
    panels = []
    for joint in LEG_JOINT_NAMES:
        for side in ("r", "l"):
            panels.append((f"{joint}_{side}", f"{joint.replace('_', ' ')} ({SIDE_NAMES[side]})"))
    return _vs_reference(
        trajectories,
        truth,
        panels,
        (6, 2),
        "Leg joint angles against the reference (Fig. 8)",
        start=start,
        length=length,
    )


# =========================================================================== Fig. 6
def _derivatives(trajectory: Any) -> tuple[np.ndarray, np.ndarray]:
    t = trajectory.t
    v = trajectory.v if trajectory.v is not None else np.gradient(trajectory.q, t, axis=0)
    a = trajectory.a if trajectory.a is not None else np.gradient(v, t, axis=0)
    return v, a


def _at(t: np.ndarray, t_est: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, t_est, x[:, j]) for j in range(x.shape[1])])


def tracked_inputs(trajectory: Any, session: Any, unit: str, model: Any, *, window: tuple[float, float] | None = None):
    """Measured and predicted inputs of one unit inside the trajectory's span (or ``window``).

    Returns ``{"imu_t", "acc", "acc_pred", "gyro", "gyro_pred", "marker_t", "position",
    "position_pred"}``: the IMU frame signals (m/s², rad/s) and the central marker's
    position in R0 (m); predictions through the model from q, q̇, q̈ interpolated at the
    measurement times (q̇, q̈ by finite differences when the estimator has none).
    """
    t_est = trajectory.t
    v, a = _derivatives(trajectory)
    lo, hi = (t_est[0], t_est[-1]) if window is None else (max(window[0], t_est[0]), min(window[1], t_est[-1]))
    imu = session.imu[unit]
    sel = (imu.t >= lo) & (imu.t <= hi)
    ti = imu.t[sel]
    qi, vi, ai = _at(ti, t_est, trajectory.q), _at(ti, t_est, v), _at(ti, t_est, a)
    pred = [model.imu_measurements(qi[k], vi[k], ai[k], unit) for k in range(ti.size)]
    obs = session.markers.for_unit(unit)
    obs = obs.select(obs.role == "central")
    msel = (obs.t >= lo) & (obs.t <= hi)
    tm = obs.t[msel]
    pos_pred = [model.marker_pose(q, unit, "central")[:3, 3] for q in _at(tm, t_est, trajectory.q)]
    return {
        "imu_t": ti,
        "acc": imu.acc[sel],
        "acc_pred": np.array([p[1] for p in pred]).reshape(-1, 3),
        "gyro": imu.gyro[sel],
        "gyro_pred": np.array([p[0] for p in pred]).reshape(-1, 3),
        "marker_t": tm,
        "position": obs.position[msel],
        "position_pred": np.array(pos_pred).reshape(-1, 3),
    }


def _rms_norm(measured: np.ndarray, predicted: np.ndarray) -> float:
    """RMS over samples of the residual vector's norm (the paper's tracking residual, Sec. III)."""
    if len(predicted) == 0:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum((measured - predicted) ** 2, axis=1))))


def tracking_residuals(trajectory: Any, session: Any) -> dict:
    """Per unit: RMS residuals of the accelerometer (m/s²), gyroscope (rad/s) and central
    marker position (m) over the whole trial, plus their means over units ("mean")."""
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(session.subject)
    out: dict[str, dict[str, float]] = {}
    for unit in [u for u in UNIT_NAMES if u in session.imu]:
        d = tracked_inputs(trajectory, session, unit, model)
        out[unit] = {
            "acc": _rms_norm(d["acc"], d["acc_pred"]),
            "gyro": _rms_norm(d["gyro"], d["gyro_pred"]),
            "position": _rms_norm(d["position"], d["position_pred"]),
        }
    if out:
        out["mean"] = {k: float(np.nanmean([v[k] for v in out.values()])) for k in ("acc", "gyro", "position")}
    return out


def inputs_vs_tracked(trajectory: Any, session: Any, *, start: float | None = None, length: float = 3.0) -> Figure:
    """Measured inputs against those predicted from the estimate through the model (paper Fig. 6).

    Rows are the units; columns the accelerometer (m/s², IMU frame), the gyroscope
    (rad/s) and the central marker's position in R0 (m).  Measured: thick grey;
    tracked: coloured (x, y, z); each title gives the RMS residual in the window.
    """
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(session.subject)
    t0 = float(trajectory.t[0]) + 0.5 if start is None else start
    units = [u for u in UNIT_NAMES if u in session.imu]
    fig, axes = plt.subplots(len(units), 3, figsize=(11, 2.3 * len(units)), sharex=True, squeeze=False)
    axis_colours = ("#d62728", "#2ca02c", "#1f77b4")
    for row, unit in zip(axes, units):
        d = tracked_inputs(trajectory, session, unit, model, window=(t0, t0 + length))
        for ax, (t, meas, pred, label) in zip(
            row,
            (
                (d["imu_t"], d["acc"], d["acc_pred"], "accelerometer (m/s²)"),
                (d["imu_t"], d["gyro"], d["gyro_pred"], "gyroscope (rad/s)"),
                (d["marker_t"], d["position"], d["position_pred"], "central marker (m)"),
            ),
        ):
            for k in range(3):
                ax.plot(t, meas[:, k], "-", color="0.6", lw=2.0, label="measured" if k == 0 else None)
                if len(pred):
                    ax.plot(t, pred[:, k], "-", color=axis_colours[k], lw=0.9, label="xyz"[k] + " tracked")
            ax.set_title(f"{unit}: {label}, RMS residual {_rms_norm(meas, pred):.3g}", fontsize=9)
            ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    _title_and_legend(fig, f"Inputs against tracked, {trajectory.method} (Fig. 6)", handles, labels, 4)
    return fig


# =========================================================================== Fig. 9 and 5
def fourier_coefficients(trajectory: Any) -> Figure | None:
    """EKF-FS Fourier coefficients (paper Fig. 9).

    With a time series of coefficients in the diagnostics (``fourier_coefficients``
    of shape (N, 18, 1 + 2 N_H) with ``fourier_t`` (N,)) their evolution over time is
    drawn; with only the final coefficients (18, 1 + 2 N_H), their amplitudes per
    harmonic.  None when the trajectory has no Fourier coefficients.
    """
    coeffs = trajectory.diagnostics.get("fourier_coefficients")
    if coeffs is None:
        return None
    coeffs = np.asarray(coeffs, dtype=float)
    t = trajectory.diagnostics.get("fourier_t")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    show = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")
    if coeffs.ndim == 3 and t is not None:
        for k, name in enumerate(show[:3]):
            j = COORDINATE_INDEX[name]
            axes[0].plot(t, coeffs[:, j, 0] * RAD2DEG, color=METHOD_COLOURS[k], label=f"a0 {name}")
            for h in range(1, min(3, (coeffs.shape[2] - 1) // 2 + 1)):
                amp = np.hypot(coeffs[:, j, 2 * h - 1], coeffs[:, j, 2 * h]) * RAD2DEG
                axes[1].plot(t, amp, color=METHOD_COLOURS[k], lw=1.0 / h, label=f"|c{h}| {name}")
        axes[0].set_xlabel("time (s)")
        axes[1].set_xlabel("time (s)")
        title = "Fourier coefficients over time (Fig. 9)"
    else:
        final = coeffs.reshape(18, -1)
        n_h = (final.shape[1] - 1) // 2
        x = np.arange(n_h + 1)
        width = 0.8 / len(show)
        for k, name in enumerate(show):
            j = COORDINATE_INDEX[name]
            amp = [abs(final[j, 0])] + [np.hypot(final[j, 2 * h - 1], final[j, 2 * h]) for h in range(1, n_h + 1)]
            axes[0].bar(x + k * width, np.array(amp) * RAD2DEG, width, color=METHOD_COLOURS[k % 7], label=name)
        axes[0].set_xticks(x + 0.4 - width / 2, ["a0"] + [f"h{h}" for h in range(1, n_h + 1)])
        axes[0].set_ylabel("amplitude (deg)")
        omega = trajectory.diagnostics.get("omega_final")
        axes[1].axis("off")
        axes[1].text(
            0.0,
            0.5,
            "Final coefficients only (this run stored no time series).\n"
            + (f"gait frequency ω = {omega:.3f} rad/s ({omega / (2 * np.pi):.3f} Hz)" if omega else ""),
            fontsize=9,
        )
        title = "Fourier coefficients at the end of the trial (Fig. 9)"
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def rmsd_vs_harmonics(rmsd_by_harmonics: dict[int, dict[str, float]] | None) -> Figure | None:
    """RMSD of Fourier fits of the reference against N_H (paper Fig. 5), per coordinate.

    ``rmsd_by_harmonics[n_h][coordinate] = rmsd_deg``; None when absent.
    """
    if not rmsd_by_harmonics:
        return None
    n_h = sorted(rmsd_by_harmonics)
    names = list(rmsd_by_harmonics[n_h[0]])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, name in enumerate(names):
        ax.plot(n_h, [rmsd_by_harmonics[n][name] for n in n_h], "o-", color=METHOD_COLOURS[k % 7], label=name)
    ax.set_xlabel("number of harmonics N_H")
    ax.set_ylabel("RMSD (deg)")
    ax.set_title("Fourier fit of the reference against N_H (Fig. 5)", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def fourier_fit_rmsd(t: np.ndarray, q: np.ndarray, frequency_hz: float, harmonics=range(1, 9)) -> dict:
    """RMSD (deg) of least-squares Fourier fits of each leg coordinate with N_H harmonics (Eq. 10)."""
    out = {}
    names = [f"{j}_r" for j in ("hip_flexion", "knee_angle", "ankle_angle")]
    w = 2 * np.pi * frequency_hz
    for n_h in harmonics:
        A = design_matrix(t, w, n_h)
        out[n_h] = {}
        for name in names:
            y = q[:, COORDINATE_INDEX[name]] * RAD2DEG
            coef, *_ = np.linalg.lstsq(A, y, rcond=None)
            out[n_h][name] = float(np.sqrt(np.mean((A @ coef - y) ** 2)))
    return out


# =========================================================================== clinical grid
def _normative():
    try:
        from gaitsam.gait.gps import load_schwartz2008

        return load_schwartz2008()
    except (ImportError, FileNotFoundError, ValueError):
        return None


def cycle_curves(trajectory: Any, subject: Any, events: dict) -> dict:
    """Per side: the 9 clinical variables (K strides × 101 points, deg), their 1-σ
    uncertainty from the covariance (K × 101, or None) and toe-off percentages."""
    from gaitsam.gait.events import GaitEvents
    from gaitsam.gait.normalise import normalise_cycle
    from gaitsam.gait.trial import stride_kinematics
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(subject)
    points = {n: model.point_positions_batch(trajectory.q, n) for n in ("sacrum", "heel_r", "heel_l")}
    toes = {s: model.point_positions_batch(trajectory.q, f"toe_{s}") for s in ("r", "l")}
    ev = GaitEvents(
        heel_strikes={s: np.asarray(v) for s, v in events["heel_strikes"].items()},
        toe_offs={s: np.asarray(v) for s, v in events["toe_offs"].items()},
        strides={s: [tuple(p) for p in v] for s, v in events["strides"].items()},
        rejected={},
        overground=bool(events.get("overground", False)),
    )
    strides = stride_kinematics(trajectory, ev, points, toes, "")
    std = trajectory.q_std()
    out = {}
    for side in ("r", "l"):
        mine = [s for s in strides if s.side == side]
        if not mine:
            continue
        curves = {v: np.array([s.variables[v] for s in mine]) for v, _ in GRID_PANELS}
        sigma = None
        if std is not None:
            sigma = {}
            for v, coord in _VARIABLE_COORDINATE.items():
                j = COORDINATE_INDEX[coord.format(s=side)]
                sigma[v] = np.array(
                    [normalise_cycle(trajectory.t, std[:, j], a, b) * RAD2DEG for a, b in ev.strides[side]]
                )
        toe_off = []
        for a, b in ev.strides[side]:
            to = ev.toe_offs[side][(ev.toe_offs[side] > a) & (ev.toe_offs[side] < b)]
            if to.size:
                toe_off.append(100.0 * (to[0] - a) / (b - a))
        out[side] = {"curves": curves, "sigma": sigma, "toe_off_percent": toe_off, "n": len(mine)}
    return out


def _curve_limits(values: list[np.ndarray], bands: list[np.ndarray], pad: float = 0.08) -> tuple[float, float]:
    """y-limits that hold ``values`` (curves and the normal band), padded by ``pad`` of their
    range, and the uncertainty ``bands`` up to half that range beyond them."""

    def extent(arrays):
        v = np.concatenate([np.ravel(x) for x in arrays]) if arrays else np.zeros(0)
        v = v[np.isfinite(v)]
        return (float(v.min()), float(v.max())) if v.size else None

    held = extent(values) or (-1.0, 1.0)
    span = max(held[1] - held[0], 1.0)
    lo, hi = held[0] - pad * span, held[1] + pad * span
    band = extent(bands)
    if band is not None:
        lo = min(lo, max(band[0], held[0] - 0.5 * span))
        hi = max(hi, min(band[1], held[1] + 0.5 * span))
    return lo, hi


def kinematics_grid(trajectory: Any, subject: Any, events: dict | None, *, title: str = "") -> Figure | None:
    """The clinical kinematics grid over 0–100 % of the gait cycle.

    Mean over strides per side (left red, right blue) with each stride thin, the
    ±2σ band of the estimator's marginal covariance around the mean (where the
    estimator gives one), the Schwartz et al. 2008 normative mean ± 1 SD in grey
    (free speed), and the mean toe-off of each side as a vertical line.

    Each panel's y-axis holds the curves and the normal band (the 1st–99th percentile
    of the single strides, so that one wild stride does not flatten the others), and
    the ±2σ bands up to half that range beyond them; a wider band is clipped, and the
    title says so.  The title mentions
    the bands only when the figure draws one.
    """
    if not events or not any(events.get("strides", {}).values()):
        return None
    data = cycle_curves(trajectory, subject, events)
    if not data:
        return None
    normative = _normative()
    pct = np.linspace(0.0, 100.0, 101)
    fig, axes = plt.subplots(3, 3, figsize=(10.5, 8.0), sharex=True)
    drew_band, clipped = False, False
    for ax, (var, label) in zip(axes.flat, GRID_PANELS):
        held: list[np.ndarray] = []  # what the axis must show
        bands: list[np.ndarray] = []
        if normative is not None:
            x = np.linspace(0.0, 100.0, normative.mean[var].size)
            low, high = normative.mean[var] - normative.sd[var], normative.mean[var] + normative.sd[var]
            ax.fill_between(x, low, high, color=NORMATIVE_COLOUR, alpha=0.6, lw=0, label=f"normal ({normative.name})")
            held += [low, high]
        for side in ("l", "r"):
            if side not in data:
                continue
            d = data[side]
            c = d["curves"][var]
            colour = SIDE_COLOURS[side]
            for k in range(c.shape[0]):
                ax.plot(pct, c[k], color=colour, lw=0.4, alpha=0.35, rasterized=True)
            mean = c.mean(axis=0)
            ax.plot(pct, mean, color=colour, lw=1.6, label=f"{SIDE_NAMES[side]} (n = {d['n']})")
            held += [mean, np.percentile(c, [1, 99], axis=0)]
            if d["sigma"] is not None and var in d["sigma"]:
                s = d["sigma"][var].mean(axis=0)
                ax.fill_between(pct, mean - 2 * s, mean + 2 * s, color=colour, alpha=0.2, lw=0, label=f"±2σ {side}")
                bands += [mean - 2 * s, mean + 2 * s]
                drew_band = True
            if d["toe_off_percent"]:
                ax.axvline(np.mean(d["toe_off_percent"]), color=colour, ls="--", lw=0.9)
        lo, hi = _curve_limits(held, bands)
        ax.set_ylim(lo, hi)
        if bands and (min(np.min(b) for b in bands) < lo or max(np.max(b) for b in bands) > hi):
            clipped = True
        ax.set_title(label, fontsize=9)
        ax.set_xlim(0, 100)
        ax.tick_params(labelsize=7)
        ax.axhline(0.0, color="0.3", lw=0.4)
    for ax in axes[-1]:
        ax.set_xlabel("% gait cycle", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("deg", fontsize=8)
    handles, labels = axes[1, 0].get_legend_handles_labels()
    note = " — dashed: toe-off"
    if drew_band:
        note += "; bands: ±2σ from the covariance" + (" (clipped where wider than the curves)" if clipped else "")
    _title_and_legend(fig, (title or f"Kinematics, {trajectory.method}") + note, handles, labels, min(6, len(labels)))
    fig.gaitsam_bands = {"drawn": drew_band, "clipped": clipped}
    return fig


# =========================================================================== visibility
def visibility_over_cycle(session: Any, events: dict, n_bins: int = 50) -> dict:
    """Per unit and role: fraction of camera frames in which any camera saw the marker,
    per bin of the gait cycle (strides of the unit's side; the sacrum uses the right side)."""
    obs = session.markers
    frames, first = np.unique(obs.frame, return_index=True)
    frame_t = obs.t[first]
    edges = np.linspace(0.0, 100.0, n_bins + 1)
    out: dict[str, dict[str, np.ndarray]] = {}
    for unit in UNIT_NAMES:
        if unit not in session.imu:
            continue
        side = "l" if unit.endswith("_l") else "r"
        strides = events.get("strides", {}).get(side, [])
        if not strides:
            continue
        out[unit] = {}
        for role in MARKER_ROLES:
            sel = (obs.unit == unit) & (obs.role == role)
            seen = np.isin(frames, np.unique(obs.frame[sel]))
            hits = np.zeros(n_bins)
            total = np.zeros(n_bins)
            for a, b in strides:
                m = (frame_t >= a) & (frame_t < b)
                pct = 100.0 * (frame_t[m] - a) / (b - a)
                idx = np.clip(np.searchsorted(edges, pct, side="right") - 1, 0, n_bins - 1)
                np.add.at(total, idx, 1)
                np.add.at(hits, idx, seen[m].astype(float))
            with np.errstate(invalid="ignore", divide="ignore"):
                out[unit][role] = np.where(total > 0, hits / np.maximum(total, 1), np.nan)
    return out


def marker_visibility(session: Any, events: dict | None) -> Figure | None:
    """Marker visibility over the gait cycle, per unit and marker role (percent of strides)."""
    if not events or len(session.markers) == 0:
        return None
    vis = visibility_over_cycle(session, events)
    if not vis:
        return None
    pct = np.linspace(1.0, 99.0, 50)
    fig, axes = plt.subplots(1, len(vis), figsize=(3.6 * len(vis), 2.8), sharey=True, squeeze=False)
    for ax, (unit, roles) in zip(axes[0], vis.items()):
        for k, (role, frac) in enumerate(roles.items()):
            ax.plot(pct, 100 * frac, color=METHOD_COLOURS[k], label=role)
        side = "l" if unit.endswith("_l") else "r"
        to = events.get("toe_offs", {}).get(side, [])
        strides = events.get("strides", {}).get(side, [])
        tos = [100 * (x - a) / (b - a) for a, b in strides for x in to if a < x < b]
        if tos:
            ax.axvline(np.mean(tos), color=SIDE_COLOURS[side], ls="--", lw=0.9, label="toe-off")
        ax.set_title(unit, fontsize=9)
        ax.set_xlabel("% gait cycle", fontsize=8)
        ax.set_ylim(-5, 105)
        ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("frames with the marker seen (%)", fontsize=8)
    axes[0, -1].legend(fontsize=7)
    fig.suptitle("Marker visibility over the gait cycle", fontsize=10)
    fig.tight_layout()
    return fig


__all__ = [
    "CLINICAL_SIGN",
    "GRID_PANELS",
    "cycle_curves",
    "fourier_coefficients",
    "fourier_fit_rmsd",
    "inputs_vs_tracked",
    "kinematics_grid",
    "legs_vs_reference",
    "marker_visibility",
    "pelvis_vs_reference",
    "rmsd_vs_harmonics",
    "save_figure",
    "tracked_inputs",
    "tracking_residuals",
    "visibility_over_cycle",
]
