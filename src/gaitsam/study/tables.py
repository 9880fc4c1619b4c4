"""The paper's comparison tables over all sessions of a study, as CSV, Markdown and LaTeX.

- **Table I**: per-DoF RMSD and CC, mean ± SD over sessions, per method, with the
  paired-test p-value of each method against the first one (Mallat et al. 2021,
  Table I; rows from :func:`gaitsam.gait.metrics.paper_table_rows`).
- **Table II**: stride-length RMSD (cm) and NRMSD (% of the mean reference stride)
  per side, pooled over every matched stride of every session, and GDI mean ± SD
  per method next to the truth's GDI (the paper's Table II).
- **Table III**: the p-values of every pair of methods, for RMSD and CC of each
  Table I row, with the test used (paired t, or Wilcoxon when the χ² test rejects
  normality of the differences: :func:`gaitsam.gait.statistics.paired_comparison`).

The CSV files are long-format numbers (one value per row, full precision) for
further analysis; Markdown and LaTeX are the formatted tables.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaitsam.io.atomic import atomic_write_text
from gaitsam.study.spec import StudySpec

TABLE_NAMES = ("table_i", "table_ii", "table_iii", "runs")


@dataclass
class Table:
    """A formatted table plus its numbers in long format."""

    name: str
    title: str
    columns: list[str]
    rows: list[list[str]]
    data: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_markdown(self) -> str:
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.columns) + " |"]
        lines.append("|" + "|".join(["---"] + ["---:"] * (len(self.columns) - 1)) + "|")
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        lines += [""] + [f"_{n}_" for n in self.notes]
        return "\n".join(lines).rstrip() + "\n"

    def to_latex(self) -> str:
        def esc(s: str) -> str:
            s = s.replace("\\", r"\textbackslash{}")
            for a, b in (("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")):
                s = s.replace(a, b)
            return s.replace("±", r"$\pm$").replace("°", r"$^\circ$").replace("θ", r"$\theta$").replace("—", "--")

        spec = "l" + "r" * (len(self.columns) - 1)
        out = [r"\begin{table}[t]", r"\centering", rf"\caption{{{esc(self.title)}}}", rf"\begin{{tabular}}{{{spec}}}"]
        out += [r"\hline", " & ".join(esc(c) for c in self.columns) + r" \\", r"\hline"]
        out += [" & ".join(esc(c) for c in r) + r" \\" for r in self.rows]
        out += [r"\hline", r"\end{tabular}"]
        out += [rf"\par\footnotesize {esc(n)}" for n in self.notes]
        out += [r"\end{table}"]
        return "\n".join(out) + "\n"

    def to_csv(self) -> str:
        buf = io.StringIO()
        keys: list[str] = []
        for row in self.data:
            keys += [k for k in row if k not in keys]
        writer = csv.DictWriter(buf, fieldnames=keys or ["empty"], lineterminator="\n")
        writer.writeheader()
        for row in self.data:
            writer.writerow({k: _csv_value(row.get(k)) for k in keys})
        return buf.getvalue()

    def to_html(self) -> str:
        from html import escape

        head = "".join(f"<th>{escape(c)}</th>" for c in self.columns)
        body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in r) + "</tr>" for r in self.rows)
        notes = "".join(f"<p class='note'>{escape(n)}</p>" for n in self.notes)
        return f"<table><caption>{escape(self.title)}</caption><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>{notes}"


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return str(v)


def _mean_sd(values: list[float], digits: int) -> str:
    x = np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size == 0:
        return "—"
    if x.size == 1:
        return f"{x[0]:.{digits}f}"
    return f"{x.mean():.{digits}f} ± {x.std(ddof=1):.{digits}f}"


def _p_text(p: float | None) -> str:
    if p is None or not np.isfinite(p):
        return "—"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


# =========================================================================== collecting
@dataclass
class PairRecord:
    """One complete pair's numbers, read from its results folder."""

    session: str
    label: str
    method: str
    rows: list[dict] | None  # Table I rows of this session
    joint_errors: dict | None
    stride_lengths: dict | None
    gdi: dict | None
    truth_gdi: dict | None
    wall_time_s: float | None


def record_from_results(session: str, label: str, res: Any) -> PairRecord:
    """The numbers of one pair from its :class:`gaitsam.results.RunResults`."""
    m = res.metrics or {}
    timings = res.diagnostics.get("timings", {}) or res.diagnostics.get("online", {})
    return PairRecord(
        session=session,
        label=label,
        method=res.method,
        rows=m.get("table_i_rows"),
        joint_errors=m.get("joint_errors"),
        stride_lengths=m.get("stride_lengths"),
        gdi=res.gdi,
        truth_gdi=m.get("truth_gdi"),
        wall_time_s=timings.get("wall_time_s"),
    )


def collect(pairs: list, *, verify: bool = True) -> tuple[list[PairRecord], list[str]]:
    """Read every complete pair's results; returns the records and notes on missing pairs."""
    from gaitsam.results import ResultsError, RunResults

    records, notes = [], []
    for pair in pairs:
        try:
            res = RunResults.load(pair.out, verify=verify)
        except (ResultsError, FileNotFoundError, ValueError) as e:
            err = Path(pair.error_file)
            reason = "failed (see its .error.json)" if err.is_file() else f"not complete ({e})"
            notes.append(f"{pair.key}: {reason}")
            continue
        if res.flagged:  # its errors against the truth are real numbers; the flag says it is no result to use
            notes.append(f"{pair.key}: flagged, not certified ({res.flagged[0]})")
        records.append(record_from_results(pair.session, pair.label, res))
    return records, notes


# =========================================================================== Table I and III
def _row_values(records: list[PairRecord], label: str) -> dict[str, dict[str, tuple[float, float]]]:
    """session → row label → (rmsd, cc) for one method label."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for r in records:
        if r.label == label and r.rows:
            out[r.session] = {row["label"] + "|" + row["group"]: (row["rmsd"], row["cc"]) for row in r.rows}
    return out


def _paired(a: dict, b: dict, row: str, which: int) -> tuple[Any, int]:
    from gaitsam.gait.statistics import StatisticsError, paired_comparison

    sessions = sorted(set(a) & set(b))
    x = [a[s][row][which] for s in sessions]
    y = [b[s][row][which] for s in sessions]
    ok = [i for i in range(len(x)) if x[i] is not None and y[i] is not None and np.isfinite(x[i]) and np.isfinite(y[i])]
    if len(ok) < 2:
        return None, len(ok)
    try:
        return paired_comparison(np.array([x[i] for i in ok]), np.array([y[i] for i in ok])), len(ok)
    except StatisticsError:
        return None, len(ok)


def table_i(records: list[PairRecord], labels: list[str], *, p_values: bool = True) -> Table:
    """Table I; ``p_values=False`` leaves out the p columns (one session: nothing to test)."""
    values = {lab: _row_values(records, lab) for lab in labels}
    template = next((r.rows for r in records if r.rows), None)
    columns = ["DoF", "unit"]
    for lab in labels:
        columns += [f"{lab} RMSD", f"{lab} CC"]
    ref = labels[0]
    compared = labels[1:] if p_values else []
    for lab in compared:
        columns.append(f"p RMSD {lab} vs {ref}")
    rows, data = [], []
    for trow in template or []:
        key = trow["label"] + "|" + trow["group"]
        name = f"{trow['label']} ({trow['group']})" if trow["label"] == "Mean" else trow["label"]
        row = [name, trow["unit"]]
        for lab in labels:
            rm = [v[key][0] for v in values[lab].values()]
            cc = [v[key][1] for v in values[lab].values()]
            row += [_mean_sd(rm, 2), _mean_sd(cc, 2)]
            arr_r = np.array([x for x in rm if x is not None and np.isfinite(x)])
            arr_c = np.array([x for x in cc if x is not None and np.isfinite(x)])
            data.append(
                {
                    "row": trow["label"],
                    "group": trow["group"],
                    "unit": trow["unit"],
                    "method": lab,
                    "n_sessions": int(arr_r.size),
                    "rmsd_mean": float(arr_r.mean()) if arr_r.size else None,
                    "rmsd_sd": float(arr_r.std(ddof=1)) if arr_r.size > 1 else None,
                    "cc_mean": float(arr_c.mean()) if arr_c.size else None,
                    "cc_sd": float(arr_c.std(ddof=1)) if arr_c.size > 1 else None,
                }
            )
        for lab in compared:
            comp, _ = _paired(values[lab], values[ref], key, 0)
            row.append(_p_text(comp.p_value if comp else None))
        rows.append(row)
    n = {lab: len(values[lab]) for lab in labels}
    notes = [
        "Mean ± SD over sessions ("
        + ", ".join(f"{lab}: n = {n[lab]}" for lab in labels)
        + "); RMSD in cm for translations, deg for angles; leg rows average left and right."
    ]
    if compared:
        notes.append(f"p: paired test of each method's per-session RMSD against {ref} (Table III has them all).")
    if template is None:
        notes.append("No complete pair has a truth to compare with: Table I is empty.")
    return Table("table_i", "Table I: joint kinematics against the reference (RMSD and CC)", columns, rows, data, notes)


def table_iii(records: list[PairRecord], labels: list[str]) -> Table:
    values = {lab: _row_values(records, lab) for lab in labels}
    template = next((r.rows for r in records if r.rows), None)
    combos = list(itertools.combinations(labels, 2))
    columns = ["DoF"]
    for a, b in combos:
        columns += [f"{a} vs {b}: p RMSD", f"{a} vs {b}: p CC"]
    rows, data = [], []
    tests = set()
    for trow in template or []:
        key = trow["label"] + "|" + trow["group"]
        row = [f"{trow['label']} ({trow['group']})" if trow["label"] == "Mean" else trow["label"]]
        for a, b in combos:
            for which, what in ((0, "rmsd"), (1, "cc")):
                comp, n = _paired(values[a], values[b], key, which)
                row.append(_p_text(comp.p_value if comp else None) + ("*" if comp and comp.significant else ""))
                if comp:
                    tests.add(comp.test)
                data.append(
                    {
                        "row": trow["label"],
                        "group": trow["group"],
                        "measure": what,
                        "method_a": a,
                        "method_b": b,
                        "n_sessions": n,
                        "test": comp.test if comp else None,
                        "statistic": comp.statistic if comp else None,
                        "p_value": comp.p_value if comp else None,
                        "mean_difference": comp.mean_difference if comp else None,
                        "significant": comp.significant if comp else None,
                    }
                )
        rows.append(row)
    notes = [
        "Paired tests over sessions (α = 0.05, * significant): "
        + (", ".join(sorted(tests)) if tests else "none possible (fewer than 2 paired sessions)")
        + "; the χ² test of normality of the differences chooses paired t or Wilcoxon."
    ]
    if not combos:
        notes.append("Only one method: no pairs to test.")
    return Table("table_iii", "Table III: p-values between methods", columns, rows, data, notes)


# =========================================================================== Table II
def _gdi_values(gdi: dict | None, side: str) -> float | None:
    """The GDI of one side from a gdi.json, tolerant of ``{"r": 98.1}`` or ``{"r": {"gdi": ...}}``."""
    if not gdi:
        return None
    v = gdi.get(side)
    if v is None and isinstance(gdi.get("gdi"), dict):
        v = gdi["gdi"].get(side)
    if isinstance(v, dict):
        v = v.get("gdi", v.get("mean"))
    if isinstance(v, list):
        v = float(np.mean(v)) if v else None
    return float(v) if isinstance(v, int | float) and np.isfinite(v) else None


def _pooled_strides(records: list[PairRecord], side: str) -> dict | None:
    n, sq, ref, n_ref = 0, 0.0, 0.0, 0
    for r in records:
        s = (r.stride_lengths or {}).get(side)
        if not s:
            continue
        n_ref += s.get("n_reference", 0)
        if not s.get("n_strides"):
            continue
        k = s["n_strides"]
        n += k
        sq += k * s["rmsd_cm"] ** 2
        ref += k * s["mean_reference_m"]
    if n == 0:
        return None
    rmsd_cm = math.sqrt(sq / n)
    return {
        "n_strides": n,
        "n_reference": n_ref,
        "rmsd_cm": rmsd_cm,
        "nrmsd_percent": rmsd_cm / (ref / n * 100.0) * 100.0,
    }


def table_ii(records: list[PairRecord], labels: list[str]) -> Table:
    columns = [
        "method",
        "stride RMSD R (cm)",
        "NRMSD R (%)",
        "stride RMSD L (cm)",
        "NRMSD L (%)",
        "strides matched R / L",
        "GDI R",
        "GDI L",
    ]
    rows, data = [], []
    truth_done = False
    for lab in labels + ["reference"]:
        if lab == "reference":
            recs = [r for r in records if r.truth_gdi]
            if truth_done or not recs:
                continue
            # One reference per session (every method of a session shares its truth).
            seen, uniq = set(), []
            for r in recs:
                if r.session not in seen:
                    seen.add(r.session)
                    uniq.append(r)
            g = {s: [_gdi_values(r.truth_gdi, s) for r in uniq] for s in ("r", "l")}
            rows.append(["reference (truth)", "—", "—", "—", "—", "—", _mean_sd(g["r"], 2), _mean_sd(g["l"], 2)])
            data.append({"method": "reference", "gdi_r": _nanmean(g["r"]), "gdi_l": _nanmean(g["l"])})
            continue
        recs = [r for r in records if r.label == lab]
        row = [lab]
        entry: dict[str, Any] = {"method": lab}
        matched = []
        for side in ("r", "l"):
            p = _pooled_strides(recs, side)
            row += [f"{p['rmsd_cm']:.2f}" if p else "—", f"{p['nrmsd_percent']:.2f}" if p else "—"]
            entry[f"stride_rmsd_cm_{side}"] = p["rmsd_cm"] if p else None
            entry[f"stride_nrmsd_percent_{side}"] = p["nrmsd_percent"] if p else None
            entry[f"n_strides_{side}"] = p["n_strides"] if p else 0
            n_ref = sum(((r.stride_lengths or {}).get(side) or {}).get("n_reference", 0) for r in recs)
            entry[f"n_reference_strides_{side}"] = n_ref
            matched.append(f"{p['n_strides'] if p else 0}/{n_ref}")
        row.append(" / ".join(matched))
        g = {s: [_gdi_values(r.gdi, s) for r in recs] for s in ("r", "l")}
        row += [_mean_sd(g["r"], 2), _mean_sd(g["l"], 2)]
        entry["gdi_r"] = _nanmean(g["r"])
        entry["gdi_l"] = _nanmean(g["l"])
        rows.append(row)
        data.append(entry)
    notes = [
        "Stride lengths from FK of the estimated angles (Zeni events, Supakkul treadmill lengths); a stride is compared "
        "when both its heel strikes are within 0.2 s of a true stride's (matched/true counts shown), pooled over all "
        "sessions; NRMSD relative to the mean reference stride."
    ]
    if not any(r.gdi for r in records):
        notes.append("GDI: not available (no gdi.json in the results; gaitsam.gait.gdi missing or no strides).")
    return Table("table_ii", "Table II: stride length and Gait Deviation Index", columns, rows, data, notes)


def _nanmean(values: list) -> float | None:
    x = np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    return float(x.mean()) if x.size else None


def runs_table(records: list[PairRecord], labels: list[str], missing: list[str]) -> Table:
    columns = ["session"] + [f"{lab} mean angle RMSD (deg)" for lab in labels]
    sessions = sorted({r.session for r in records})
    rows, data = [], []
    for s in sessions:
        row = [s]
        for lab in labels:
            r = next((x for x in records if x.session == s and x.label == lab), None)
            v = r.joint_errors["mean_angle_rmsd_deg"] if r and r.joint_errors else None
            row.append(f"{v:.2f}" if v is not None else "—")
            if r:
                data.append({"session": s, "method": lab, "mean_angle_rmsd_deg": v, "wall_time_s": r.wall_time_s})
        rows.append(row)
    return Table("runs", "Per-session mean angle RMSD", columns, rows, data, list(missing))


# =========================================================================== writing
def study_tables(spec: StudySpec, pairs: list) -> dict[str, Table]:
    """Tables I–III (and the per-session runs table) over every complete pair."""
    labels = [m.label for m in spec.methods]
    records, missing = collect(pairs)
    tables = {"runs": runs_table(records, labels, missing)}
    if "joints" in spec.metrics:
        tables["table_i"] = table_i(records, labels)
        tables["table_iii"] = table_iii(records, labels)
    if {"strides", "gdi"} & set(spec.metrics):
        tables["table_ii"] = table_ii(records, labels)
    return tables


def write_tables(tables: dict[str, Table], folder: str | Path) -> dict[str, list[Path]]:
    folder = Path(folder)
    out = {}
    for name, table in tables.items():
        out[name] = [
            atomic_write_text(folder / f"{name}.csv", table.to_csv()),
            atomic_write_text(folder / f"{name}.md", table.to_markdown()),
            atomic_write_text(folder / f"{name}.tex", table.to_latex()),
        ]
    return out


def write_study_tables(spec: StudySpec, pairs: list) -> dict[str, list[Path]]:
    return write_tables(study_tables(spec, pairs), spec.output / "tables")
