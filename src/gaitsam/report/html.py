"""Self-contained HTML reports: one file with every table and figure embedded.

Figures are embedded as base64 PNG (their SVG twins are written beside the report
for publication), the style sheet is inline, and nothing is fetched from the
network, so the report opens offline in any browser and can be mailed as one file.
"""

from __future__ import annotations

import base64
import datetime as _dt
import json
from html import escape
from pathlib import Path
from typing import Any

from gaitsam import __version__
from gaitsam.io.atomic import atomic_write_text

CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.6em; border-bottom: 2px solid #1f77b4; padding-bottom: .2em; }
h2 { font-size: 1.25em; margin-top: 1.8em; color: #1f4e79; }
table { border-collapse: collapse; margin: .8em 0; font-size: .85em; }
caption { text-align: left; font-weight: bold; padding: .3em 0; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #eef3f8; }
td:first-child, th:first-child { text-align: left; }
tr:nth-child(even) td { background: #fafafa; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: .85em; color: #555; }
.note { font-size: .8em; color: #555; margin: .2em 0; }
.meta { font-size: .85em; color: #555; }
details { margin: .6em 0; font-size: .85em; }
pre { background: #f6f6f6; padding: .6em; overflow-x: auto; }
"""


def _img(png: Path, caption: str) -> str:
    data = base64.b64encode(Path(png).read_bytes()).decode("ascii")
    return (
        f"<figure><img alt='{escape(caption)}' src='data:image/png;base64,{data}'>"
        f"<figcaption>{escape(caption)}</figcaption></figure>"
    )


def _page(title: str, body: list[str]) -> str:
    created = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<meta name='viewport' content='width=device-width, initial-scale=1'><title>{escape(title)}</title>"
        f"<style>{CSS}</style></head><body>"
        f"<h1>{escape(title)}</h1><p class='meta'>gaitsam {escape(__version__)} — {created}</p>"
        + "\n".join(body)
        + "</body></html>\n"
    )


def _summary_table(results: dict[str, Any]) -> str:
    cols = [
        "method",
        "samples",
        "wall time (s)",
        "× real time",
        "mean angle RMSD (deg)",
        "mean angle CC",
        "pelvis transl. RMSD (cm)",
        "strides R / L",
        "GDI R / L",
        "GPS (deg)",
    ]
    rows = []
    for label, res in results.items():
        diag = res.diagnostics
        timing = diag.get("timings") or diag.get("online") or {}
        wall = timing.get("wall_time_s")
        rtf = timing.get("real_time_factor")
        e = (res.metrics or {}).get("joint_errors") or {}
        strides = (res.events or {}).get("strides", {})
        gdi = res.gdi or {}

        def num(x, fmt):
            return format(x, fmt) if isinstance(x, int | float) else "—"

        g = " / ".join(num((gdi.get(s) or {}).get("gdi"), ".1f") for s in ("r", "l"))
        gps = num((gdi.get("gps") or {}).get("overall"), ".2f")
        rows.append(
            [
                label,
                str(len(res.trajectory)),
                num(wall, ".1f"),
                num(rtf, ".1f"),
                num(e.get("mean_angle_rmsd_deg"), ".2f"),
                num(e.get("mean_angle_cc"), ".2f"),
                num(e.get("mean_translation_rmsd_cm"), ".2f"),
                f"{len(strides.get('r', []))} / {len(strides.get('l', []))}",
                g,
                gps,
            ]
        )
    head = "".join(f"<th>{escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><caption>Summary per method</caption><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _spatiotemporal_table(results: dict[str, Any]) -> str:
    """Spatio-temporal parameters per method and side (mean ± SD over strides), from ``strides.csv``."""
    from gaitsam.gait.strides import Stride, StrideError, spatiotemporal_summary

    fields = (
        ("stride_time_s", "stride time (s)", 1.0, 2),
        ("cadence_steps_per_min", "cadence (steps/min)", 1.0, 1),
        ("stance_percent", "stance (%)", 1.0, 1),
        ("stride_length_m", "stride length (m)", 1.0, 3),
        ("step_width_m", "step width (cm)", 100.0, 1),
    )
    cols = ["method", "side", "strides"] + [label for _, label, _, _ in fields]
    rows = []
    for label, res in results.items():
        if not res.strides:
            continue
        try:
            summary = spatiotemporal_summary([Stride(**{**r, "side": str(r["side"])}) for r in res.strides])
        except (StrideError, TypeError, ValueError):
            continue
        for side in ("r", "l"):
            stats = summary["sides"].get(side)
            if not stats:
                continue
            row = [label, "right" if side == "r" else "left", str(summary["n_strides"][side])]
            for key, _, scale, digits in fields:
                m, sd = stats[key]["mean"], stats[key]["sd"]
                row.append(
                    "—"
                    if m is None
                    else f"{m * scale:.{digits}f}" + ("" if sd is None else f" ± {sd * scale:.{digits}f}")
                )
            rows.append(row)
    if not rows:
        return ""
    head = "".join(f"<th>{escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return (
        "<table><caption>Spatio-temporal parameters (mean ± SD over strides)</caption>"
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def _residuals_table(results: dict[str, Any], session: Any) -> str:
    from gaitsam.report.figures import tracking_residuals

    cols = ["method", "accelerometer (m/s²)", "gyroscope (rad/s)", "marker position (cm)"]
    rows = []
    for label, res in results.items():
        r = tracking_residuals(res.trajectory, session).get("mean")
        if r:
            rows.append([label, f"{r['acc']:.3f}", f"{r['gyro']:.3f}", f"{100 * r['position']:.2f}"])
    head = "".join(f"<th>{escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return (
        "<table><caption>Tracking residuals: RMS over the trial, mean over the units (paper Sec. III)</caption>"
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def _figures_for_session(
    results: dict[str, Any], session: Any | None, fig_dir: Path, prefix: str = "", *, svg: bool = True
) -> list[str]:
    """Draw every figure that the data allow (PNG and SVG into ``fig_dir``); return the HTML blocks."""
    from gaitsam.report import figures as F

    parts: list[str] = []

    def emit(fig, stem: str, caption: str) -> None:
        if fig is None:
            return
        paths = F.save_figure(fig, fig_dir, prefix + stem, svg=svg)
        parts.append(_img(paths["png"], caption))

    subject = session.subject if session is not None else None
    truth = getattr(session, "truth", None)
    if subject is not None:
        parts.append("<h2 id='kinematics'>Clinical kinematics over the gait cycle</h2>")
        for label, res in results.items():
            fig = F.kinematics_grid(res.trajectory, subject, res.events, title=f"Kinematics, {label}")
            bands = getattr(fig, "gaitsam_bands", {})
            shaded = "; shaded: ±2σ from the estimator's covariance" if bands.get("drawn") else ""
            shaded += " (clipped where wider than the curves)" if bands.get("clipped") else ""
            emit(
                fig,
                f"kinematics_grid_{label}",
                f"{label}: clinical kinematics (left red, right blue; grey: Schwartz 2008 normal ±1 SD; "
                f"dashed: toe-off{shaded}).",
            )
        from gaitsam.report.coverage import coverage_table

        parts.append(coverage_table(results))
    trajectories = {label: res.trajectory for label, res in results.items()}
    parts.append("<h2>Joint coordinates against the reference</h2>")
    emit(F.pelvis_vs_reference(trajectories, truth), "fig7_pelvis", "Pelvis coordinates per method (paper Fig. 7).")
    emit(F.legs_vs_reference(trajectories, truth), "fig8_legs", "Leg joint angles per method (paper Fig. 8).")
    if session is not None:
        parts.append("<h2>Inputs against tracked</h2>")
        parts.append(_residuals_table(results, session))
        for label, res in results.items():
            emit(
                F.inputs_vs_tracked(res.trajectory, session),
                f"fig6_inputs_{label}",
                f"{label}: measured inputs (grey) against the model's predictions from the estimate (paper Fig. 6).",
            )
            break  # one method is enough to read the residuals; the others are in their run reports
    fourier = [(label, res) for label, res in results.items() if "fourier_coefficients" in res.trajectory.diagnostics]
    if fourier or truth is not None:
        parts.append("<h2>Fourier model</h2>")
    for label, res in fourier:
        emit(
            F.fourier_coefficients(res.trajectory), f"fig9_fourier_{label}", f"{label}: Fourier coefficients (Fig. 9)."
        )
    if truth is not None:
        first = next(iter(results.values()))
        hs = (first.events or {}).get("heel_strikes", {}).get("r", [])
        if len(hs) >= 3:
            import numpy as np

            freq = 1.0 / float(np.median(np.diff(hs)))
            emit(
                F.rmsd_vs_harmonics(F.fourier_fit_rmsd(truth.t, truth.q, freq)),
                "fig5_rmsd_vs_nh",
                f"RMSD of Fourier fits of the reference with N_H harmonics at the stride frequency {freq:.2f} Hz "
                "(paper Fig. 5, Eq. 10).",
            )
    if session is not None:
        first = next(iter(results.values()))
        parts.append("<h2>Marker visibility</h2>")
        emit(
            F.marker_visibility(session, first.events),
            "marker_visibility",
            "Share of camera frames in which each marker is seen, over the gait cycle (events from "
            f"{next(iter(results))}).",
        )
    return parts


ANIMATION_SECONDS = 10.0
"""Length of the report's 3D animation (from the start of the trial, after the skipped convergence)."""
ANIMATION_RATE_HZ = 25.0


def _animation_section(results: dict[str, Any], session: Any | None) -> str:
    """The report's 3D animation of the first method (with covariance when one has it)."""
    from gaitsam.report.scene3d import build_scene, iframe, legend_text, scene_html

    if session is None:
        return "<p class='note'>3D animation: the session is needed for the subject's model; left out.</p>"
    label, res = next(
        ((k, r) for k, r in results.items() if r.trajectory.q_cov is not None), next(iter(results.items()))
    )
    t = res.trajectory.t
    start = float(t[0]) + float(res.provenance.get("options", {}).get("skip_s", 0.0) or 0.0)
    scene = build_scene(
        res.trajectory,
        session.subject,
        session,
        rate_hz=ANIMATION_RATE_HZ,
        t_start=min(start, float(t[-1])),
        t_end=min(start + ANIMATION_SECONDS, float(t[-1])),
    )
    legend = legend_text(session.subject.name, label, 2.0, res.trajectory.q_cov is not None)
    page = scene_html(scene, title=f"{session.name or 'session'} — {label}", legend=legend)
    return (
        "<h2 id='animation'>3D animation</h2>"
        f"<p class='note'>{escape(label)}, {scene.duration:.1f} s from t = {scene.t0:.2f} s; drag to turn, scroll to "
        "zoom; Controls → Animations for play, pause and the time slider (<code>gaitsam view</code> shows the "
        "whole trial).</p>" + iframe(page)
    )


class ReportError(ValueError):
    """Results that cannot go into one report; the message says what to do instead."""


def session_identity(res: Any) -> tuple[str, str]:
    """(name, fingerprint) of the session a results folder was estimated from.

    The fingerprint is the SHA-256 of the session files' checksums recorded in the
    provenance, so the same trial copied elsewhere is the same session.
    """
    import hashlib

    inputs = res.provenance.get("inputs", {}) or {}
    files = inputs.get("files_sha256") or {}
    if files:
        key = hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()
    else:
        key = str(inputs.get("session_folder") or inputs.get("session_name") or "")
    return str(inputs.get("session_name") or ""), key


def check_one_session(results: dict[str, Any]) -> None:
    """Raise :class:`ReportError` when the results come from different sessions."""
    groups: dict[str, list[str]] = {}
    names: dict[str, str] = {}
    for label, res in results.items():
        name, key = session_identity(res)
        groups.setdefault(key, []).append(f"{label} ({res.folder})")
        names[key] = name or "unnamed"
    if len(groups) > 1:
        listing = "; ".join(f"session {names[k]}: {', '.join(v)}" for k, v in groups.items())
        raise ReportError(
            f"these results come from {len(groups)} different sessions ({listing}); a report compares methods on "
            "one session: run `gaitsam report` once per session, or compare sessions with a study (`gaitsam compare`)"
        )


def _provenance(results: dict[str, Any]) -> str:
    blocks = []
    for label, res in results.items():
        p = res.provenance
        short = {k: p.get(k) for k in ("method", "config_file", "overrides", "git_revision", "packages", "input_key")}
        short["config"] = p.get("config")
        blocks.append(
            f"<details><summary>{escape(label)}: provenance (results folder {escape(str(res.folder))})</summary>"
            f"<pre>{escape(json.dumps(short, indent=2, default=str))}</pre></details>"
        )
    return "<h2>Provenance</h2>" + "".join(blocks)


def figures_folder(html: Path) -> Path:
    """Where the PNG/SVG files of report ``html`` go: ``<stem>_figures/`` beside it."""
    return html.with_name(f"{html.stem}_figures")


def run_report(
    results: dict[str, Any],
    session: Any | None,
    out: str | Path,
    *,
    title: str | None = None,
    svg: bool = True,
) -> Path:
    """Write one session's report comparing its methods; returns the HTML path.

    Parameters
    ----------
    results : dict label → RunResults
        The results folders of this session (one or several methods).
    session : Session or None
        The session (for the subject, the inputs and the truth); without it the
        clinical grid, Fig. 6 and marker visibility are left out.
    out : path
        The HTML file; figures go to :func:`figures_folder` beside it.
    svg : bool
        Also write each figure as SVG (the HTML embeds the PNGs).
    """
    from gaitsam.study.tables import record_from_results, table_i, table_ii

    out = Path(out)
    check_one_session(results)
    name = session.name if session is not None else ""
    labels = list(results)
    records = [record_from_results(name, label, res) for label, res in results.items()]
    body = [_summary_table(results), _animation_section(results, session)]
    if any(r.rows for r in records):
        body.append("<h2 id='accuracy'>Accuracy against the truth</h2>")
        # One session: the paired tests of Table III need at least two sessions (gaitsam compare).
        body.append(table_i(records, labels, p_values=False).to_html())
        body.append(table_ii(records, labels).to_html())
    body.append(_spatiotemporal_table(results))
    notes = sorted({n for res in results.values() for n in res.diagnostics.get("gait_notes", [])})
    if notes:
        body.append("".join(f"<p class='note'>gait analysis: {escape(n)}</p>" for n in notes))
    body += _figures_for_session(results, session, figures_folder(out), svg=svg)
    body.append(_provenance(results))
    page = _page(title or f"gaitsam report: {name or 'session'}", body)
    return atomic_write_text(out, page)


def study_html(spec: Any, out: str | Path | None = None) -> Path:
    """Write a study's report: Tables I–III over all sessions, per-session numbers and the
    figures of the first session with every complete method."""
    from gaitsam.results import ResultsError, RunResults
    from gaitsam.session import Session, SessionError
    from gaitsam.study.runner import plan_pairs, plan_sessions
    from gaitsam.study.tables import study_tables

    out = Path(out) if out is not None else spec.output / "report.html"
    sessions = plan_sessions(spec)
    pairs = plan_pairs(spec, sessions)
    tables = study_tables(spec, pairs)
    body = [
        f"<p>{len(sessions)} session(s) × {len(spec.methods)} method(s): "
        + escape(", ".join(m.label for m in spec.methods))
        + "</p>"
    ]
    for name in ("table_i", "table_ii", "table_iii", "runs"):
        if name in tables:
            body.append(tables[name].to_html())
    for session_name, folder, _ in sessions:
        results = {}
        for pair in pairs:
            if pair.session == session_name:
                try:
                    results[pair.label] = RunResults.load(pair.out)
                except (ResultsError, FileNotFoundError, ValueError):
                    continue
        if not results:
            continue
        try:
            session = Session.load(folder)
        except SessionError:
            session = None
        body.append(f"<h2>Figures of session {escape(session_name)}</h2>")
        body += _figures_for_session(results, session, figures_folder(out), prefix=f"{session_name}_")
        break
    return atomic_write_text(out, _page(f"gaitsam study: {spec.name}", body))
