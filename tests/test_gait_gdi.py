"""GDI, GPS, gait variables and stride tables, on the shipped real control strides."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX, DEG2RAD, N_DOF
from gaitsam.gait.gdi import GdiBasis, GdiError, build_gdi_basis, gait_deviation_index, leave_one_subject_out_gdi
from gaitsam.gait.gps import (
    GpsError,
    gait_profile_score,
    gait_variable_scores,
    load_schwartz2008,
    normative_from_strides,
    overall_gait_profile_score,
    score_strides,
    session_overall_gps,
)
from gaitsam.gait.stride_table import StrideKinematics, StrideTableError, read_stride_table, stride_table_csv
from gaitsam.gait.variables import (
    GAIT_VARIABLES,
    GaitVariableError,
    foot_progression_angle,
    gait_variables_from_coordinates,
)


@pytest.fixture(scope="module")
def controls(repo_root):
    return read_stride_table(repo_root / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv")


@pytest.fixture(scope="module")
def basis(controls):
    return build_gdi_basis(controls)


def _scaled(strides, k):
    out = copy.deepcopy(strides)
    for s in out:
        s.variables = {v: k * c for v, c in s.variables.items()}
    return out


def test_controls_table_shape(controls) -> None:
    assert len(controls) == 84
    assert len({s.session for s in controls}) == 42
    assert all(set(s.variables) == set(GAIT_VARIABLES) for s in controls)


def test_controls_score_100_pm_10_by_construction(controls, basis) -> None:
    gdi = basis.score(controls)
    assert gdi.mean() == pytest.approx(100.0, abs=1e-9)
    assert gdi.std(ddof=1) == pytest.approx(10.0, abs=1e-9)
    assert basis.variance_explained > 0.98  # Schwartz & Rozumalski: 15 features keep ~98 %


def test_leave_one_subject_out_controls_near_100(controls) -> None:
    gdi = leave_one_subject_out_gdi(controls)
    assert np.all(np.isfinite(gdi))
    assert gdi.mean() == pytest.approx(100.0, abs=3.0)
    assert 7.0 < gdi.std(ddof=1) < 14.0


def test_gdi_invariances(controls, basis) -> None:
    test = controls[:5]
    # Scaling every curve (controls and test) by the same factor leaves the GDI unchanged:
    # distances scale, ln distances shift, the z-score does not move.
    scaled_basis = build_gdi_basis(_scaled(controls, 3.0))
    assert np.allclose(scaled_basis.score(_scaled(test, 3.0)), basis.score(test), atol=1e-9)
    # A stride scored against itself (twice, or in a batch) gets the same GDI.
    assert np.allclose(basis.score([test[0], test[0]]), basis.score([test[0]])[0])
    # The controls' mean stride is the most normal of all, and still finite.
    mean_stride = StrideKinematics(
        "mean", "l", "0", {v: np.mean([s.variables[v] for s in controls], axis=0) for v in GAIT_VARIABLES}
    )
    g_mean = basis.score([mean_stride])[0]
    assert np.isfinite(g_mean) and g_mean > basis.score(controls).max()
    # A growing knee-flexion deviation lowers the GDI monotonically.
    devs = []
    for offset in (0.0, 5.0, 10.0, 20.0, 40.0):
        s = copy.deepcopy(controls[0])
        s.variables["knee_flexion"] = s.variables["knee_flexion"] + offset
        devs.append(basis.score([s])[0])
    assert all(a > b for a, b in itertools.pairwise(devs[1:]))
    assert devs[-1] < 70.0


def test_basis_round_trip_and_default(tmp_path, controls, basis) -> None:
    path = basis.save(tmp_path / "basis.json")
    loaded = GdiBasis.load(path)
    assert np.allclose(loaded.score(controls[:4]), basis.score(controls[:4]))
    import json

    doc = json.loads(path.read_text())
    doc["ln_distance_sd"] = 0.0
    (tmp_path / "broken.json").write_text(json.dumps(doc))
    with pytest.raises(GdiError, match="non-positive"):
        GdiBasis.load(tmp_path / "broken.json")
    default = GdiBasis.load()
    assert "Fukuchi" in default.source and default.n_controls == 84
    assert np.allclose(gait_deviation_index(controls[:4]), basis.score(controls[:4]))


def test_bad_input_clear_errors_never_nan(controls, basis) -> None:
    with pytest.raises(GdiError, match="too few"):
        build_gdi_basis(controls[:10])
    missing = copy.deepcopy(controls[0])
    del missing.variables["foot_progression"]
    with pytest.raises(GaitVariableError, match=r"missing gait variables.*foot_progression"):
        basis.score([missing])
    radians = _scaled([controls[0]], DEG2RAD)[0]
    with pytest.raises(GaitVariableError, match="radians"):
        basis.score([radians])
    nan = copy.deepcopy(controls[0])
    nan.variables["knee_flexion"][10] = np.nan
    with pytest.raises(GaitVariableError, match="NaN"):
        basis.score([nan])
    with pytest.raises(GdiError, match="at least 2 subjects"):
        leave_one_subject_out_gdi(controls[:30], ["one"] * 30)


def test_stride_table_round_trip_and_errors(tmp_path, controls) -> None:
    path = tmp_path / "strides.csv"
    path.write_text(stride_table_csv(controls[:3]))
    back = read_stride_table(path)
    assert [s.key for s in back] == [s.key for s in controls[:3]]
    assert np.allclose(back[1].variables["hip_flexion"], controls[1].variables["hip_flexion"], atol=1e-4)
    bad = tmp_path / "bad.csv"
    bad.write_text("SessionID,Side,VariableName\nA,L,KneeAngles\n")
    with pytest.raises(StrideTableError, match="missing columns"):
        read_stride_table(bad)
    text = stride_table_csv(controls[:1]).replace("\nWBDS01,L,", "\nWBDS01,X,", 1)
    bad.write_text(text)
    with pytest.raises(StrideTableError, match="row 2: Side"):
        read_stride_table(bad)


def test_gps_known_answers(controls) -> None:
    normative = normative_from_strides(controls)
    offset = StrideKinematics("s", "l", "1", {v: normative.mean[v] + 5.0 for v in GAIT_VARIABLES})
    gvs = gait_variable_scores(offset, normative)
    assert all(g == pytest.approx(5.0) for g in gvs.values())
    assert gait_profile_score(gvs) == pytest.approx(5.0)
    right = {v: 0.0 for v in GAIT_VARIABLES}
    left = {v: (3.0 if v.startswith("pelvis") else 0.0) for v in GAIT_VARIABLES}
    # Overall GPS counts the pelvis once: 3 of 15 variables at 3° → sqrt(27/15).
    assert overall_gait_profile_score(left, right) == pytest.approx(np.sqrt(27.0 / 15.0))


def test_gps_of_controls_against_schwartz(repo_root, controls) -> None:
    normative = load_schwartz2008(repo_root / "data" / "gdi" / "Schwartz2008.json", "Free")
    rows = score_strides(controls, normative)
    overall = np.array(list(session_overall_gps(rows).values()))
    assert overall.size == 42
    # Healthy adults from another lab: a GPS of ~5–7° (Baker et al. 2009 give ~5–6° for
    # their unimpaired reference); these controls average 6.2°.
    assert 4.0 < overall.mean() < 8.0
    with pytest.raises(GpsError, match="speed class"):
        load_schwartz2008(repo_root / "data" / "gdi" / "Schwartz2008.json", "Jogging")


def test_gait_variables_from_model_coordinates() -> None:
    q = np.zeros((3, N_DOF))
    q[:, COORDINATE_INDEX["knee_angle_r"]] = -60.0 * DEG2RAD  # OpenSim: negative = flexion
    q[:, COORDINATE_INDEX["pelvis_tilt"]] = -10.0 * DEG2RAD  # OpenSim −tilt = anterior tilt
    out = gait_variables_from_coordinates(q, "r", np.zeros(3))
    assert np.allclose(out["knee_flexion"], 60.0)
    assert np.allclose(out["pelvis_tilt"], 10.0)
    # Foot progression: walking +X; a right foot whose toe points 10° to the left is internal.
    heel = np.zeros((1, 3))
    toe_in = np.array([[np.cos(np.deg2rad(10)), 0.0, -np.sin(np.deg2rad(10))]])
    assert foot_progression_angle(heel, toe_in, [1.0, 0, 0], "r")[0] == pytest.approx(10.0)
    assert foot_progression_angle(heel, toe_in, [1.0, 0, 0], "l")[0] == pytest.approx(-10.0)
