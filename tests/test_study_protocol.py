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

from gaitsam.gait.analysis import GaitAnalysis, analyse_coordinates
from gaitsam.gait.gdi import leave_one_subject_out_gdi as loso_reference
from gaitsam.gait.statistics import paired_comparison
from gaitsam.gait.stride_table import StrideKinematics, read_stride_table
from gaitsam.gait.strides import Stride
from gaitsam.study.protocol import (
    RAW,
    REFERENCE,
    SubjectGait,
    distinct_subject_config,
    distinct_subject_of_seed,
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
    # Held out of 41 distinct healthy controls, a healthy control scores as the controls do: 100 ± 10.
    assert abs(expected.mean() - 100.0) < 1.0 and 9.0 < expected.std() < 12.0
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


def test_distinct_subjects_one_per_seed_and_only_the_motion_changes():
    from gaitsam.sim.config import load_preset
    from gaitsam.sim.motion import find_motion_file

    subjects = [distinct_subject_of_seed(k)[0] for k in range(1, 6)]
    assert len(set(subjects)) == 5
    assert distinct_subject_of_seed(7) == distinct_subject_of_seed(1)  # seeds sharing a motion: one subject
    base = load_preset("paper2021")
    config = distinct_subject_config(base, 2)
    assert config.motion.source == distinct_subject_of_seed(2)[1] != base.motion.source
    assert find_motion_file(config.motion.source).is_file()
    assert replace(config, motion=base.motion) == base


@pytest.fixture(scope="module")
def distinct_truths() -> list[SubjectGait]:
    """20 s of the true treadmill walking of five distinct Fukuchi subjects (no sensors)."""
    from gaitsam.model import LowerLimbModel
    from gaitsam.sim.motion import TreadmillGait, VariabilityConfig, load_template
    from gaitsam.sim.simulate import place_on_treadmill

    model = LowerLimbModel()
    out = []
    for k in range(1, 6):
        subject, motion = distinct_subject_of_seed(k)
        setup = place_on_treadmill(load_template(motion), model)
        gait = TreadmillGait(
            setup.template, VariabilityConfig(), np.random.default_rng(k), pelvis_height=setup.pelvis_height
        )
        t = np.arange(0.0, 20.0, 0.01)
        truth = analyse_coordinates(t, gait.evaluate(t)[0], model=model, belt_speed=setup.belt_speed, session=subject)
        knee = [replace(s, variables={**s.variables, "knee_flexion": s.variables["knee_flexion"] + 5.0}) for s in truth.kinematics]  # fmt: skip
        methods = {"same": truth, "knee+5": replace(truth, kinematics=knee)}
        out.append(SubjectGait(f"seed{k}", subject, truth, None, methods))
    return out


def test_loso_gdi_of_distinct_subjects(distinct_truths):
    gdi = leave_one_subject_out_gdi(distinct_truths, ["same", "knee+5"])
    strides = [k for s in distinct_truths for k in s.reference.kinematics]
    n = {s.subject: len(s.reference.kinematics) for s in distinct_truths}
    # Each subject against a basis of the four others' strides, as gait.gdi computes it independently.
    expected = loso_reference(strides, [k.session for k in strides])  # the stride's session is its subject here
    np.testing.assert_allclose(gdi.strides(REFERENCE), expected, atol=1e-9)
    for s in distinct_truths:
        fold = gdi.folds[s.subject]
        assert fold["n_subjects"] == 4 and fold["n_strides"] == len(strides) - n[s.subject]
    # A method whose strides are the reference's: ΔGDI = 0 for every subject and side.
    for side in ("r", "l", None):
        assert gdi.subject_means("same", side) == gdi.subject_means(REFERENCE, side)
    assert set(gdi.subject_means("knee+5")) == set(n) and gdi.subject_means("knee+5") != gdi.subject_means(REFERENCE)
    assert any(note.startswith("GDI caution: a basis from fewer than 9") for note in gdi.notes)
    assert "GDI bases: 4 other subject(s)" in gdi.notes[0]
