"""The paper's result tables (Mallat et al. 2021, Tables I–III) as data, and as text.

A :class:`ResultTable` is a title, a header and rows of cells grouped in
sections; :meth:`ResultTable.to_csv`, :meth:`~ResultTable.to_markdown` and
:meth:`~ResultTable.to_latex` render it.  The builders take per-subject results
(one entry per subject, in the same subject order for every method, since the
tests are paired):

- :func:`table_i`: per-DoF RMSD and CC (mean ± SD over subjects, leg joints
  averaged over left and right) for each method, and the p-values of the paired
  comparison of two methods;
- :func:`table_ii`: stride-length RMSD and NRMSD per side and method, and the GDI
  (mean ± SD) per method;
- :func:`table_iii`: p-values of the paired comparisons of stride-length RMSD and
  GDI between method pairs.

p-values come from :func:`gaitsam.gait.statistics.paired_comparison` (paired
t-test, or Wilcoxon when the χ² normality test rejects); the test used is kept in
:attr:`ResultTable.tests`.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from gaitsam.gait.metrics import paper_table_rows
from gaitsam.gait.statistics import paired_comparison


@dataclass
class ResultTable:
    """A titled table: ``sections`` is a list of (section title, rows); a row is a list of cells."""

    title: str
    header: list[str]
    sections: list[tuple[str, list[list[str]]]]
    tests: list[dict] = field(default_factory=list)

    def rows(self) -> list[list[str]]:
        out = []
        for name, rows in self.sections:
            if name:
                out.append([name] + [""] * (len(self.header) - 1))
            out.extend(rows)
        return out

    def to_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self.header)
        writer.writerows(self.rows())
        return buf.getvalue()

    def to_markdown(self) -> str:
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.header) + " |"]
        lines.append("|" + "|".join("---" for _ in self.header) + "|")
        for name, rows in self.sections:
            if name:
                lines.append("| **" + name + "** |" + " |" * (len(self.header) - 1))
            lines.extend("| " + " | ".join(r) + " |" for r in rows)
        return "\n".join(lines) + "\n"

    def to_latex(self) -> str:
        def esc(s: str) -> str:
            s = s.replace("\\", r"\textbackslash{}").replace("&", r"\&").replace("%", r"\%").replace("_", r"\_")
            return s.replace("±", r"$\pm$").replace("θ", r"$\theta$")

        cols = "l" + "c" * (len(self.header) - 1)
        lines = [r"\begin{table}", r"\centering", rf"\caption{{{esc(self.title)}}}", rf"\begin{{tabular}}{{{cols}}}"]
        lines += [r"\hline", " & ".join(esc(h) for h in self.header) + r" \\", r"\hline"]
        for name, rows in self.sections:
            if name:
                lines.append(rf"\multicolumn{{{len(self.header)}}}{{l}}{{\textbf{{{esc(name)}}}}} \\")
            lines += [" & ".join(esc(c) for c in r) + r" \\" for r in rows]
        lines += [r"\hline", r"\end{tabular}", r"\end{table}"]
        return "\n".join(lines) + "\n"


def mean_sd(values: Sequence[float], decimals: int) -> str:
    """``"m ± sd"`` over finite values (SD with ddof 1; 0 for a single value)."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return "–"
    sd = x.std(ddof=1) if x.size > 1 else 0.0
    return f"{x.mean():.{decimals}f} ± {sd:.{decimals}f}"


def _p(a: Sequence[float], b: Sequence[float], label: str, tests: list[dict]) -> str:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    if np.count_nonzero(ok) < 2:
        return "–"
    res = paired_comparison(a[ok], b[ok])
    tests.append({"row": label, **res.to_dict()})
    return f"{res.p_value:.3f}"


def table_i(methods: Mapping[str, Sequence[dict]], *, compare: tuple[str, str] | None = None) -> ResultTable:
    """Table I: per-DoF RMSD and CC per method, and paired p-values between two methods.

    Parameters
    ----------
    methods : dict method name → list of per-subject :func:`~gaitsam.gait.metrics.joint_errors` dicts
        Same subject order for every method.
    compare : (str, str), optional
        The two methods to test; default the first two when there are at least two.
    """
    names = list(methods)
    if not names:
        raise ValueError("table_i needs at least one method")
    n_subjects = {len(v) for v in methods.values()}
    if len(n_subjects) != 1 or 0 in n_subjects:
        raise ValueError(f"every method needs the same (non-zero) number of subjects, got {sorted(n_subjects)}")
    compare = compare or (tuple(names[:2]) if len(names) >= 2 else None)
    per_method = {m: [paper_table_rows(e) for e in errs] for m, errs in methods.items()}
    header = [""]
    for m in names:
        header += [f"{m} RMSD", f"{m} CC"]
    if compare:
        header += [f"p RMSD ({compare[0]}/{compare[1]})", "p CC"]
    tests: list[dict] = []
    sections: dict[str, list[list[str]]] = {"translation": [], "angle": []}
    template = per_method[names[0]][0]
    for i, row in enumerate(template):
        unit = row["unit"]
        cells = [f"{row['label']} [{unit}]" if row["label"] == "Mean" else row["label"]]
        for m in names:
            rmsd = [subj[i]["rmsd"] for subj in per_method[m]]
            cc = [subj[i]["cc"] for subj in per_method[m]]
            cells += [mean_sd(rmsd, 1), mean_sd(cc, 2)]
        if compare:
            if row["label"] == "Mean":
                cells += ["", ""]
            else:
                a, b = (per_method[c] for c in compare)
                cells.append(_p([s[i]["rmsd"] for s in a], [s[i]["rmsd"] for s in b], f"{row['label']} RMSD", tests))
                cells.append(_p([s[i]["cc"] for s in a], [s[i]["cc"] for s in b], f"{row['label']} CC", tests))
        sections[row["group"]].append(cells)
    return ResultTable(
        title="Joint trajectories against the reference: RMSD and CC, mean ± SD over subjects "
        "(leg joints: average of left and right)",
        header=header,
        sections=[("Pelvic translations [cm]", sections["translation"]), ("Joint angles [deg]", sections["angle"])],
        tests=tests,
    )


def table_ii(
    stride_errors: Mapping[str, Mapping[str, Sequence[dict]]],
    gdi: Mapping[str, Sequence[float]],
) -> ResultTable:
    """Table II: stride-length RMSD [cm] and NRMSD [%] per side and method; GDI per method.

    Parameters
    ----------
    stride_errors : method → side ("Right"/"Left") → per-subject
        :func:`~gaitsam.gait.metrics.stride_length_errors` dicts.
    gdi : method (or "reference") → GDI values (per subject or per stride).
    """
    names = list(stride_errors)
    header = ["Stride lengths"]
    for m in names:
        header += [f"{m} RMSD [cm]", f"{m} NRMSD [%]"]
    rows = []
    sides = list(next(iter(stride_errors.values())).keys()) if names else []
    for side in sides:
        cells = [side]
        for m in names:
            errs = stride_errors[m][side]
            cells += [mean_sd([e["rmsd_cm"] for e in errs], 1), mean_sd([e["nrmsd_percent"] for e in errs], 1)]
        rows.append(cells)
    width = len(header)
    gdi_header = ["GDI", *list(gdi)] + [""] * (width - 1 - len(gdi))
    gdi_row = ["", *[mean_sd(v, 2) for v in gdi.values()]] + [""] * (width - 1 - len(gdi))
    return ResultTable(
        title="Stride lengths (RMSD, NRMSD = RMSD / mean reference stride length) and GDI, over all subjects and strides",
        header=header,
        sections=[("", rows), ("", [gdi_header[:width], gdi_row[:width]])],
    )


def table_iii(
    stride_rmsd: Mapping[str, Mapping[str, Sequence[float]]],
    gdi: Mapping[str, Sequence[float]],
    *,
    stride_pairs: Sequence[tuple[str, str]],
    gdi_pairs: Sequence[tuple[str, str]],
) -> ResultTable:
    """Table III: p-values of paired comparisons of stride-length RMSD (per side) and of GDI.

    Parameters
    ----------
    stride_rmsd : method → side → per-subject stride-length RMSD (cm)
    gdi : method → per-subject (or per-stride, matched) GDI
    stride_pairs, gdi_pairs : the (method A, method B) pairs to test
    """
    tests: list[dict] = []
    width = 1 + max(len(stride_pairs), len(gdi_pairs))

    def pad(cells: list[str]) -> list[str]:
        return cells + [""] * (width - len(cells))

    sides = list(next(iter(stride_rmsd.values())).keys())
    rows = [pad(["Stride lengths RMSD", *[f"{a} / {b}" for a, b in stride_pairs]])]
    for side in sides:
        rows.append(
            pad(
                [side]
                + [
                    _p(stride_rmsd[a][side], stride_rmsd[b][side], f"stride {side} {a}/{b}", tests)
                    for a, b in stride_pairs
                ]
            )
        )
    rows.append(pad(["GDI", *[f"{a} / {b}" for a, b in gdi_pairs]]))
    rows.append(pad([""] + [_p(gdi[a], gdi[b], f"GDI {a}/{b}", tests) for a, b in gdi_pairs]))
    return ResultTable(
        title="p-values of the paired tests of stride-length RMSD and GDI",
        header=pad(["p-values"]),
        sections=[("", rows)],
        tests=tests,
    )
