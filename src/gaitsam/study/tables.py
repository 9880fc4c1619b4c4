"""The paper's comparison tables over all sessions of a study, as CSV, Markdown and LaTeX.

- **Table I**: per-DoF RMSD and CC, mean ± SD over sessions, per method, with the
  paired-test p-value of each method against the first one (Mallat et al. 2021,
  Table I; rows from :func:`gaitsam.gait.metrics.paper_table_rows`); **Table I tests**
  has the p-values of every pair of methods for each row's RMSD and CC.
- **Table II** (the paper's): stride-length RMSD (cm) and NRMSD (%) per side as mean ±
  SD over subjects, for the raw marker data and each method, and the GDI of every
  method and of the reference, scored leave one subject out (:mod:`gaitsam.study.protocol`).
- **Table III** (the paper's): paired tests between the raw data, the methods and the
  reference, on the per-subject stride-length RMSD (per side) and GDI.

Tests are paired t, or Wilcoxon when the χ² test rejects normality of the differences
(:func:`gaitsam.gait.statistics.paired_comparison`); p-values and significance marks
follow :data:`gaitsam.gait.statistics.MIN_PAIRS_FOR_P_VALUE` and
:data:`~gaitsam.gait.statistics.MIN_PAIRS_FOR_SIGNIFICANCE`, as each table's note says.
The CSV files are long-format numbers (one value per row, full precision) for further
analysis; Markdown and LaTeX are the formatted tables.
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

TABLE_NAMES = ("table_i", "table_i_tests", "table_ii", "table_iii", "runs")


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


def _p_cell(comp: Any, n: int) -> str:
    """A p-value cell: none below MIN_PAIRS_FOR_P_VALUE pairs, a '*' only from MIN_PAIRS_FOR_SIGNIFICANCE."""
    from gaitsam.gait.statistics import MIN_PAIRS_FOR_P_VALUE, MIN_PAIRS_FOR_SIGNIFICANCE

    if comp is None or n < MIN_PAIRS_FOR_P_VALUE:
        return "—"
    star = "*" if comp.significant and n >= MIN_PAIRS_FOR_SIGNIFICANCE else ""
    return _p_text(comp.p_value) + star


def _test_record(comp: Any, **ids: Any) -> dict:
    """One paired test in the long-format CSV: its identifiers and result (None when not run)."""
    fields = ("test", "statistic", "p_value", "mean_difference", "significant")
    return {**ids, **{f: getattr(comp, f) if comp else None for f in fields}}


def _compare(x: list[float], y: list[float]) -> tuple[Any, int]:
    """Paired comparison of matched values (pairs with a missing value dropped)."""
    from gaitsam.gait.statistics import StatisticsError, paired_comparison

    ok = [i for i in range(len(x)) if x[i] is not None and y[i] is not None and np.isfinite(x[i]) and np.isfinite(y[i])]
    if len(ok) < 2:
        return None, len(ok)
    try:
        return paired_comparison(np.array([x[i] for i in ok]), np.array([y[i] for i in ok])), len(ok)
    except StatisticsError:
        return None, len(ok)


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
    session_folder: str | None = None
    t: np.ndarray | None = None
    q: np.ndarray | None = None


def record_from_results(session: str, label: str, res: Any, session_folder: str | None = None) -> PairRecord:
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
        session_folder=session_folder,
        t=res.trajectory.t,
        q=res.trajectory.q,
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
        records.append(record_from_results(pair.session, pair.label, res, pair.session_folder))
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
    sessions = sorted(set(a) & set(b))
    return _compare([a[s][row][which] for s in sessions], [b[s][row][which] for s in sessions])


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
            comp, n_pairs = _paired(values[lab], values[ref], key, 0)
            row.append(_p_cell(comp, n_pairs))
        rows.append(row)
    n = {lab: len(values[lab]) for lab in labels}
    notes = [
        "Mean ± SD over sessions ("
        + ", ".join(f"{lab}: n = {n[lab]}" for lab in labels)
        + "); RMSD in cm for translations, deg for angles; leg rows average left and right."
    ]
    if compared:
        from gaitsam.gait.statistics import significance_note

        notes.append(
            f"p: paired test of each method's per-session RMSD against {ref} (Table I tests has every pair); "
            + significance_note()
            + "."
        )
    if template is None:
        notes.append("No complete pair has a truth to compare with: Table I is empty.")
    return Table("table_i", "Table I: joint kinematics against the reference (RMSD and CC)", columns, rows, data, notes)


def table_i_tests(records: list[PairRecord], labels: list[str]) -> Table:
    """p-values of every pair of methods for the RMSD and CC of each Table I row."""
    from gaitsam.gait.statistics import significance_note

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
                row.append(_p_cell(comp, n))
                if comp:
                    tests.add(comp.test)
                ids = {"row": trow["label"], "group": trow["group"], "measure": what, "method_a": a, "method_b": b}
                data.append(_test_record(comp, n_sessions=n, **ids))
        rows.append(row)
    notes = [
        "Paired tests over sessions (α = 0.05): "
        + (", ".join(sorted(tests)) if tests else "none possible (fewer than 2 paired sessions)")
        + "; the χ² test of normality of the differences chooses paired t or Wilcoxon; "
        + significance_note()
        + "."
    ]
    if not combos:
        notes.append("Only one method: no pairs to test.")
    return Table("table_i_tests", "Table I tests: p-values between methods, per row", columns, rows, data, notes)


# =========================================================================== Table II and III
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


@dataclass
class Protocol:
    """The paper's protocol numbers of a study (:mod:`gaitsam.study.protocol`).

    ``strides[label][subject][side]`` are the per-subject stride errors of each method
    and of the raw markers (:data:`~gaitsam.study.protocol.RAW`); ``gdi`` the leave-
    one-subject-out GDI of the reference and each method.
    """

    subjects: list[str]
    strides: dict[str, dict[str, dict[str, dict]]]
    gdi: Any
    notes: list[str]


def build_protocol(records: list[PairRecord], labels: list[str]) -> Protocol | None:
    """The protocol over the sessions whose folder has a truth; None when none has."""
    from gaitsam.session import Session, SessionError
    from gaitsam.study import protocol as P
    from gaitsam.trajectory import Trajectory

    sessions, notes = [], []
    for name in dict.fromkeys(r.session for r in records):
        mine = [r for r in records if r.session == name]
        folder = next((r.session_folder for r in mine if r.session_folder), None)
        if folder is None:
            continue
        try:
            session = Session.load(folder)
        except (SessionError, OSError) as e:
            notes.append(f"{name}: session not readable for the protocol ({e})")
            continue
        if session.truth is None:
            continue
        trajectories = {r.label: Trajectory(t=r.t, q=r.q, method=r.method) for r in mine if r.q is not None}
        gait = P.session_gait(session, trajectories)
        notes += gait.notes
        sessions.append(gait)
    if not sessions:
        return None
    strides = {lab: P.per_subject_stride_errors(sessions, lab) for lab in [P.RAW, *labels]}
    gdi = P.leave_one_subject_out_gdi(sessions, labels)
    return Protocol(list(dict.fromkeys(s.subject for s in sessions)), strides, gdi, notes + gdi.notes)


def _session_protocol(records: list[PairRecord], labels: list[str]) -> Protocol:
    """Table II's numbers from the results folders alone (each session a subject; GDI on
    the results' own basis; no raw markers): a report of one session."""
    strides = {lab: {r.session: r.stride_lengths or {} for r in records if r.label == lab} for lab in labels}

    class StoredGdi:
        basis = "the basis stored with each result (gdi.json)"

        @staticmethod
        def subject_means(label: str) -> dict[str, float]:
            recs = [r for r in records if (r.label == label if label != "reference" else r.truth_gdi)]
            out = {}
            for r in recs:
                g = [_gdi_values(r.truth_gdi if label == "reference" else r.gdi, side) for side in ("r", "l")]
                g = [x for x in g if x is not None]
                if g:
                    out[r.session] = float(np.mean(g))
            return out

        @classmethod
        def strides(cls, label: str) -> np.ndarray:
            return np.array(list(cls.subject_means(label).values()))

    return Protocol(sorted({r.session for r in records}), strides, StoredGdi, [])


def _subject_values(protocol: Protocol, label: str, side: str, key: str) -> dict[str, float]:
    per = protocol.strides.get(label, {})
    return {s: v[side][key] for s, v in per.items() if v.get(side) and v[side].get(key) is not None}


def table_ii(records: list[PairRecord], labels: list[str], protocol: Protocol | None = None) -> Table:
    """The paper's Table II: stride lengths of the raw data and each method, and the GDI.

    With a :class:`Protocol` (a study): per-subject stride RMSD/NRMSD (mean ± SD over
    subjects), the raw-marker column, and the GDI scored leave one subject out; without
    (one session's report): the numbers stored with each result.
    """
    from gaitsam.study.protocol import RAW, REFERENCE

    stored = protocol is None
    protocol = protocol if protocol is not None else _session_protocol(records, labels)
    columns_for = ([RAW] if RAW in protocol.strides else []) + list(labels)
    columns = ["", *columns_for, REFERENCE]
    rows, data = [], []
    for side, side_name in (("r", "R"), ("l", "L")):
        for key, name, digits in (("rmsd_cm", "RMSD", 2), ("nrmsd_percent", "NRMSD", 2)):
            unit = "cm" if key == "rmsd_cm" else "%"
            row = [f"stride {name} {side_name} ({unit})"]
            for lab in columns_for:
                values = _subject_values(protocol, lab, side, key)
                row.append(_mean_sd(list(values.values()), digits))
                for subject, v in values.items():
                    data.append(
                        {"quantity": f"stride_{key}", "side": side, "method": lab, "subject": subject, "value": v}
                    )
            rows.append(row + ["—"])
    row = ["strides matched R / L"]
    for lab in columns_for:
        counts = [sum(v.get(side, {}).get("n_matched", v.get(side, {}).get("n_strides", 0)) for v in protocol.strides.get(lab, {}).values()) for side in ("r", "l")]  # fmt: skip
        row.append(f"{counts[0]} / {counts[1]}")
    rows.append(row + ["—"])
    gdi_row, delta_row = ["GDI"], ["GDI − reference (per subject)"]
    ref_means = protocol.gdi.subject_means(REFERENCE)
    for lab in [*columns_for, REFERENCE]:
        if lab == RAW:
            gdi_row.append("—")
            delta_row.append("—")
            continue
        values = protocol.gdi.strides(lab)
        gdi_row.append(_mean_sd(list(values), 2))
        means = protocol.gdi.subject_means(lab)
        delta = [means[s] - ref_means[s] for s in means if s in ref_means]
        delta_row.append(_mean_sd(delta, 2) if lab != REFERENCE else "—")
        data.append({"quantity": "gdi", "method": lab, "n_strides": len(values), "mean": _nanmean(list(values))})
        for subject, m in means.items():
            data.append({"quantity": "gdi_subject_mean", "method": lab, "subject": subject, "value": m})
    rows += [gdi_row, delta_row]
    n = len(protocol.subjects)
    notes = [
        f"Stride lengths from FK of the estimated angles (Zeni events, Supakkul treadmill lengths) and, for the raw "
        f"markers, from the heel and sacrum units' markers without fusion; a stride is compared when both its heel "
        f"strikes are within 0.2 s of a reference stride's; RMSD and NRMSD (of the mean reference stride) per subject, "
        f"mean ± SD over the {n} subject(s).",
        f"GDI: mean ± SD over all strides, scored with {protocol.gdi.basis}; the per-subject difference to the "
        "reference's strides of the same subject below it.",
    ]
    if stored:
        notes[0] = notes[0].replace("subject(s)", "session(s) (each taken as a subject)")
    notes += protocol.notes
    return Table("table_ii", "Table II: stride length and Gait Deviation Index", columns, rows, data, notes)


def _nanmean(values: list) -> float | None:
    x = np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    return float(x.mean()) if x.size else None


def table_iii(records: list[PairRecord], labels: list[str], protocol: Protocol | None = None) -> Table:
    """The paper's Table III: paired tests of the per-subject stride-length RMSD (raw data
    against each method, and between methods) and of the GDI (each method against the
    reference, and between methods), over subjects."""
    from gaitsam.gait.statistics import significance_note
    from gaitsam.study.protocol import RAW, REFERENCE

    protocol = protocol if protocol is not None else _session_protocol(records, labels)
    comparisons = [(lab, RAW) for lab in labels if RAW in protocol.strides]
    comparisons += [(lab, REFERENCE) for lab in labels]
    comparisons += list(itertools.combinations(labels, 2))
    columns = ["comparison", "stride RMSD R: p", "stride RMSD L: p", "GDI: p", "subjects"]
    rows, data, tests = [], [], set()
    for a, b in comparisons:
        row = [f"{a} / {b}"]
        counts = []
        for what, side in (("stride", "r"), ("stride", "l"), ("gdi", None)):
            if (what == "stride" and REFERENCE in (a, b)) or (what == "gdi" and RAW in (a, b)):
                row.append("")
                continue
            if what == "stride":
                x, y = (_subject_values(protocol, lab, side, "rmsd_cm") for lab in (a, b))
            else:
                x, y = protocol.gdi.subject_means(a), protocol.gdi.subject_means(b)
            subjects = sorted(set(x) & set(y))
            comp, n = _compare([x[s] for s in subjects], [y[s] for s in subjects])
            row.append(_p_cell(comp, n))
            counts.append(n)
            if comp:
                tests.add(comp.test)
            quantity = "stride_rmsd_cm" if what == "stride" else "gdi"
            data.append(_test_record(comp, quantity=quantity, side=side, method_a=a, method_b=b, n_subjects=n))
        row.append(str(max(counts)) if counts else "0")
        rows.append(row)
    notes = [
        "Paired tests over subjects (α = 0.05) of the per-subject stride-length RMSD and the per-subject mean GDI: "
        + (", ".join(sorted(tests)) if tests else "none possible")
        + "; the χ² test of normality of the differences chooses paired t or Wilcoxon; "
        + significance_note()
        + "."
    ]
    return Table("table_iii", "Table III: paired tests on stride lengths and GDI", columns, rows, data, notes)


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
        tables["table_i_tests"] = table_i_tests(records, labels)
    if {"strides", "gdi"} & set(spec.metrics):
        protocol = build_protocol(records, labels)
        tables["table_ii"] = table_ii(records, labels, protocol)
        tables["table_iii"] = table_iii(records, labels, protocol)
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
