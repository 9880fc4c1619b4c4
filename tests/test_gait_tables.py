"""The paper's Tables I–III built from per-subject results."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_NAMES, DEG2RAD, N_DOF, TRANSLATION_COORDINATES
from gaitsam.gait.metrics import joint_errors, stride_length_errors
from gaitsam.gait.tables import mean_sd, table_i, table_ii, table_iii


def _subject_errors(rng: np.random.Generator, noise_deg: float) -> dict:
    t = np.arange(0.0, 10.0, 0.01)
    q = np.zeros((t.size, N_DOF))
    for j, name in enumerate(COORDINATE_NAMES):
        amp = 0.02 if name in TRANSLATION_COORDINATES else 15 * DEG2RAD
        q[:, j] = amp * np.sin(2 * np.pi * t + j)
    est = q.copy()
    for j, name in enumerate(COORDINATE_NAMES):
        scale = 0.005 if name in TRANSLATION_COORDINATES else noise_deg * DEG2RAD
        est[:, j] += scale * rng.normal(size=t.size)
    return joint_errors(t, est, t, q)


def test_table_i_shape_values_and_renderings() -> None:
    rng = np.random.default_rng(4)
    a = [_subject_errors(rng, 2.0) for _ in range(10)]
    b = [_subject_errors(rng, 4.0) for _ in range(10)]
    table = table_i({"EKF-CA": a, "EKF-FS": b})
    assert table.header[1:5] == ["EKF-CA RMSD", "EKF-CA CC", "EKF-FS RMSD", "EKF-FS CC"]
    (trans_name, trans), (angle_name, angles) = table.sections
    assert trans_name.startswith("Pelvic translations") and angle_name.startswith("Joint angles")
    assert [r[0] for r in trans] == ["Translation Y θ1", "Translation X θ2", "Translation Z θ3", "Mean [cm]"]
    assert len(angles) == 10 and angles[0][0] == "Pelvis tilt" and angles[-1][0] == "Mean [deg]"
    # White noise of 2 and 4 deg: RMSDs near those, and a clear difference between methods.
    assert angles[-1][1].startswith("2.0") and angles[-1][3].startswith("4.0")
    assert float(angles[0][5]) < 0.001
    assert trans[0][1].startswith("0.5")
    assert all(t["test"] in ("paired t", "wilcoxon") for t in table.tests)
    rows = list(csv.reader(io.StringIO(table.to_csv())))
    assert rows[0] == table.header and rows[1][0] == "Pelvic translations [cm]"
    md = table.to_markdown()
    assert "| Pelvis tilt |" in md
    tex = table.to_latex()
    assert r"\begin{tabular}" in tex and r"$\pm$" in tex and r"$\theta$" in tex


def test_table_ii_and_iii() -> None:
    rng = np.random.default_rng(2)
    ref = [0.75 + 0.02 * rng.normal(size=30) for _ in range(10)]
    errs = {
        "Raw data": {
            side: [stride_length_errors(r + 0.026 * rng.normal(size=30), r) for r in ref] for side in ("Right", "Left")
        },
        "EKF-FS": {
            side: [stride_length_errors(r + 0.013 * rng.normal(size=30), r) for r in ref] for side in ("Right", "Left")
        },
    }
    gdi = {"SS data": 100 + 4 * rng.normal(size=10), "EKF-FS": 98 + 8 * rng.normal(size=10)}
    t2 = table_ii(errs, gdi)
    right = t2.sections[0][1][0]
    assert right[0] == "Right" and right[1].startswith("2.") and right[3].startswith("1.")
    assert t2.sections[1][1][0][:3] == ["GDI", "SS data", "EKF-FS"]
    rmsd = {m: {s: [e["rmsd_cm"] for e in v[s]] for s in v} for m, v in errs.items()}
    t3 = table_iii(rmsd, gdi, stride_pairs=[("EKF-FS", "Raw data")], gdi_pairs=[("EKF-FS", "SS data")])
    rows = t3.sections[0][1]
    assert rows[1][0] == "Right" and float(rows[1][1]) < 0.01  # halving the error is significant
    assert 0.0 <= float(rows[-1][1]) <= 1.0
    assert len(t3.tests) == 3


def test_mean_sd_and_bad_input() -> None:
    assert mean_sd([1.0, 2.0, 3.0], 1) == "2.0 ± 1.0"
    assert mean_sd([np.nan], 1) == "–"
    with pytest.raises(ValueError, match="same"):
        table_i({"a": [{}], "b": []})
