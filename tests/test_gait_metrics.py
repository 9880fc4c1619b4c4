"""Method-comparison metrics against analytic answers."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX, COORDINATE_NAMES, DEG2RAD, N_DOF, TRANSLATION_COORDINATES
from gaitsam.gait.metrics import (
    MetricsError,
    joint_errors,
    nrmsd,
    paper_table_rows,
    pearson_cc,
    rmsd,
    stride_length_errors,
)


def test_rmsd_cc_nrmsd_known_values() -> None:
    ref = np.array([0.0, 1.0, 2.0, 3.0])
    est = ref + np.array([1.0, -1.0, 1.0, -1.0])
    assert rmsd(est, ref) == pytest.approx(1.0)
    assert pearson_cc(2.0 * ref + 5.0, ref) == pytest.approx(1.0)
    assert pearson_cc(-ref, ref) == pytest.approx(-1.0)
    assert nrmsd(est, ref) == pytest.approx(100.0 / 3.0)
    assert nrmsd(est, ref, normaliser="mean") == pytest.approx(100.0 / 1.5)


def test_cc_of_constant_signal_is_nan_not_an_error() -> None:
    ref = np.ones(10)
    assert np.isnan(pearson_cc(np.arange(10.0), ref))


def test_bad_inputs_raise() -> None:
    with pytest.raises(MetricsError, match="shape"):
        rmsd(np.zeros(3), np.zeros(4))
    with pytest.raises(MetricsError, match="NaN"):
        rmsd(np.array([np.nan, 1.0]), np.zeros(2))
    with pytest.raises(MetricsError, match="normaliser"):
        nrmsd(np.ones(3), np.ones(3), normaliser="std")


def test_stride_length_errors_matches_paper_scale() -> None:
    ref = np.full(20, 0.75)
    est = ref + np.where(np.arange(20) % 2 == 0, 0.014, -0.014)
    out = stride_length_errors(est, ref)
    assert out["rmsd_cm"] == pytest.approx(1.4)
    assert out["nrmsd_percent"] == pytest.approx(1.4 / 75.0 * 100.0)


def _sine_trajectory(t: np.ndarray) -> np.ndarray:
    phase = 2 * np.pi * t
    q = np.zeros((t.size, N_DOF))
    for j in range(N_DOF):
        amp = 0.02 if COORDINATE_NAMES[j] in TRANSLATION_COORDINATES else 20.0 * DEG2RAD
        q[:, j] = amp * np.sin(phase + 0.3 * j)
    return q


def test_joint_errors_offsets_in_paper_units() -> None:
    t_ref = np.arange(0.0, 5.0, 0.01)
    q_ref = _sine_trajectory(t_ref)
    # Estimate on a different, coarser-but-wider clock, offset by 2 deg / 1 cm.
    t_est = np.arange(-0.5, 4.5, 1 / 60)
    q_est = _sine_trajectory(t_est)
    for j, name in enumerate(COORDINATE_NAMES):
        q_est[:, j] += 0.01 if name in TRANSLATION_COORDINATES else 2.0 * DEG2RAD
    out = joint_errors(t_est, q_est, t_ref, q_ref, skip_s=0.5)
    assert out["t_start"] >= 0.5 and out["t_end"] <= t_est[-1]  # no extrapolation
    for name in COORDINATE_NAMES:
        expected = 1.0 if name in TRANSLATION_COORDINATES else 2.0
        # Linear interpolation of a 1 Hz sine at 60 Hz errs by < 0.1 % of its amplitude.
        assert out[name]["rmsd"] == pytest.approx(expected, abs=0.03), name
        assert out[name]["cc"] > 0.999
    assert out["mean_angle_rmsd_deg"] == pytest.approx(2.0, abs=0.03)
    assert out["mean_translation_rmsd_cm"] == pytest.approx(1.0, abs=0.03)
    assert out["undefined_cc"] == []


def test_joint_errors_needs_overlap() -> None:
    t = np.linspace(0, 1, 50)
    q = np.zeros((50, N_DOF))
    with pytest.raises(MetricsError, match="share fewer"):
        joint_errors(t, q, t + 5.0, q)


def test_paper_table_rows_reproduce_table_i_means() -> None:
    # Feed Table I's EKF-CA column (legs equal left/right) and recover its "Mean" rows.
    table = {
        "pelvis_ty": (0.7, 0.96),
        "pelvis_tx": (0.7, 0.96),
        "pelvis_tz": (0.5, 0.59),
        "pelvis_tilt": (1.7, 0.54),
        "pelvis_list": (2.0, 0.56),
        "pelvis_rotation": (2.2, 0.70),
        "hip_flexion": (3.6, 0.95),
        "hip_adduction": (2.6, 0.64),
        "hip_rotation": (4.1, 0.79),
        "knee_angle": (5.1, 0.91),
        "ankle_angle": (3.1, 0.42),
        "subtalar_angle": (5.0, 0.72),
    }
    errors = {}
    for name in COORDINATE_NAMES:
        key = name if name in table else name[:-2]
        errors[name] = {"rmsd": table[key][0], "cc": table[key][1]}
    rows = paper_table_rows(errors)
    labels = [r["label"] for r in rows]
    assert labels[:4] == ["Translation Y θ1", "Translation X θ2", "Translation Z θ3", "Mean"]
    assert len(rows) == 4 + 10
    trans_mean, angle_mean = rows[3], rows[-1]
    assert round(trans_mean["rmsd"], 1) == 0.6
    assert round(angle_mean["rmsd"], 1) == 3.5  # the paper's printed mean
    assert round(angle_mean["cc"], 2) == 0.71
    assert rows[4 + 3]["rmsd"] == pytest.approx(3.6)
    assert COORDINATE_INDEX  # conventions imported for the names above
