"""The paper's protocol: leave-one-subject-out GDI, per-subject stride errors, the test policy.

Known answers: the GDI of real control strides (Fukuchi 2018, shipped) scored leave one
subject out must equal :func:`gaitsam.gait.gdi.leave_one_subject_out_gdi`; a method whose
strides are the reference's gets the reference's GDI, one with a knee 10° off a lower
one; stride errors of strides with known length errors have a known RMSD.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gaitsam.gait.analysis import GaitAnalysis
from gaitsam.gait.gdi import leave_one_subject_out_gdi as loso_reference
from gaitsam.gait.statistics import paired_comparison
from gaitsam.gait.stride_table import StrideKinematics, read_stride_table
from gaitsam.gait.strides import Stride
from gaitsam.study.protocol import (
    RAW,
    REFERENCE,
    SubjectGait,
    leave_one_subject_out_gdi,
    per_subject_stride_errors,
)
from gaitsam.study.tables import _p_cell

CONTROLS = Path(__file__).resolve().parents[1] / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv"


def _analysis(kinematics: list[StrideKinematics], strides: list[Stride] | None = None) -> GaitAnalysis:
    return GaitAnalysis("s", None, strides or [], {}, kinematics, {}, [], {}, None)


@pytest.fixture(scope="module")
def controls() -> dict[str, list[StrideKinematics]]:
    out: dict[str, list[StrideKinematics]] = {}
    for k in read_stride_table(CONTROLS):
        out.setdefault(k.session, []).append(k)
    return out


def test_leave_one_subject_out_gdi_of_the_reference_and_of_methods(controls):
    subjects = sorted(controls)  # 42 subjects, 2 strides each

    def knee_off(k: StrideKinematics) -> StrideKinematics:
        return replace(k, variables={**k.variables, "knee_flexion": k.variables["knee_flexion"] + 10.0})

    sessions = [
        SubjectGait(
            session=s,
            subject=s,
            reference=_analysis(controls[s]),
            raw=None,
            methods={"same": _analysis(controls[s]), "knee+10": _analysis([knee_off(k) for k in controls[s]])},
        )
        for s in subjects
    ]
    gdi = leave_one_subject_out_gdi(sessions, ["same", "knee+10"])
    assert "leave one subject out" in gdi.basis
    assert gdi.notes == [
        "GDI bases: 41 other subject(s), 82 reference strides each (the paper: 9 subjects, about 260 strides)"
    ]
    assert gdi.folds[subjects[0]]["n_subjects"] == 41 and gdi.folds[subjects[0]]["n_strides"] == 82
    strides = [k for s in subjects for k in controls[s]]
    expected = loso_reference(strides, [k.session for k in strides])
    np.testing.assert_allclose(gdi.strides(REFERENCE), expected, atol=1e-9)
    np.testing.assert_allclose(gdi.strides("same"), expected, atol=1e-9)
    offset = gdi.subject_means("knee+10")
    ref = gdi.subject_means(REFERENCE)
    drop = np.array([ref[s] - offset[s] for s in subjects])
    # A 10° knee offset is a gait deviation for most (a subject whose knee is below normal gets closer).
    assert np.mean(drop > 0.0) > 0.75 and drop.mean() > 3.0, drop


def test_one_subject_falls_back_on_the_shipped_basis_and_says_so(controls):
    s = sorted(controls)[0]
    one = [SubjectGait(s, s, _analysis(controls[s]), None, {"m": _analysis(controls[s])})]
    gdi = leave_one_subject_out_gdi(one, ["m"])
    assert gdi.basis == "the shipped basis of healthy controls"
    assert "fewer than the 4 a leave-one-subject-out basis needs" in gdi.notes[0]
    assert gdi.folds[s]["n_subjects"] is None and gdi.folds[s]["n_strides"] == 84
    np.testing.assert_allclose(gdi.strides("m"), gdi.strides(REFERENCE))


def _stride(side: str, k: int, length: float) -> Stride:
    a = 0.5 + 1.1 * k
    nan = float("nan")
    return Stride(side, k, a, a + 1.1, nan, 1.1, 109.0, nan, nan, length, nan, nan, nan)


def test_per_subject_stride_errors_pool_the_sessions_of_a_subject():
    ref = [_stride(side, k, 1.30) for side in "rl" for k in range(4)]
    est = [replace(s, stride_length_m=s.stride_length_m + (0.02 if s.index % 2 else -0.02)) for s in ref]
    est[0] = replace(est[0], heel_strike_s=est[0].heel_strike_s + 0.5)  # a stride that matches nothing
    sessions = [
        SubjectGait("a1", "A", _analysis([], ref), _analysis([], ref), {"m": _analysis([], est)}),
        SubjectGait("a2", "A", _analysis([], ref), _analysis([], ref), {"m": _analysis([], est)}),
        SubjectGait("b1", "B", _analysis([], ref), None, {"m": _analysis([], ref)}),
    ]
    errors = per_subject_stride_errors(sessions, "m")
    assert errors["A"]["r"]["n_matched"] == 6 and errors["A"]["l"]["n_matched"] == 8
    assert errors["A"]["l"]["rmsd_cm"] == pytest.approx(2.0)
    assert errors["A"]["l"]["nrmsd_percent"] == pytest.approx(2.0 / 1.30)
    assert errors["B"]["r"]["rmsd_cm"] == pytest.approx(0.0)
    raw = per_subject_stride_errors(sessions, RAW)
    assert set(raw) == {"A"} and raw["A"]["r"]["rmsd_cm"] == pytest.approx(0.0)


@pytest.mark.parametrize(("n", "shown", "star"), [(2, False, False), (5, True, False), (8, True, True)])
def test_p_values_and_stars_follow_the_sample_size(n, shown, star):
    rng = np.random.default_rng(n)
    a = rng.normal(size=n)
    comp = paired_comparison(a + 3.0 + 0.1 * rng.normal(size=n), a)  # a large, certain difference: p ≈ 0
    cell = _p_cell(comp, n)
    assert (cell != "—") is shown
    assert cell.endswith("*") is star
