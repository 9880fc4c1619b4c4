"""The calibration's uncertainty in the estimate's covariance: known answers of the propagation."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import tomli_w

from gaitsam.calibration.uncertainty import (
    add_calibration_uncertainty,
    calibration_covariance,
    calibration_parameters,
    coordinate_covariance,
    interpolate_covariance,
    parameter_names,
    perturbed_subject,
    sample_frames,
)
from gaitsam.conventions import COORDINATE_INDEX as CI
from gaitsam.conventions import N_DOF, THETA_M
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject
from gaitsam.trajectory import Trajectory

NAMES = parameter_names()


def _posture(knee_deg: float = -30.0) -> np.ndarray:
    """A standing-like configuration: pelvis level at 0.9 m, knees flexed."""
    q = THETA_M.copy()
    q[CI["pelvis_tx"]], q[CI["pelvis_ty"]] = 0.2, 0.9
    q[CI["knee_angle_r"]] = q[CI["knee_angle_l"]] = np.deg2rad(knee_deg)
    return q


def _with_samples(subject: Subject, samples: list[Subject]) -> Subject:
    """``subject`` carrying the covariance of ``samples`` as ``calibrate subject`` writes it."""
    theta = np.array([calibration_parameters(s, subject) for s in samples])
    out = copy.deepcopy(subject)
    out.calibration_uncertainty = {
        "samples": len(samples),
        "covariance": {"parameters": NAMES, "matrix": (theta.T @ theta / len(samples)).tolist()},
    }
    return out


def test_parameters_and_perturbed_subject_are_inverse():
    rng = np.random.default_rng(3)
    ref = Subject()
    theta = rng.normal(0.0, 1.0, len(NAMES)) * np.r_[np.tile([0.02] * 3 + [0.005] * 3, 3), [0.005] * 10]
    moved = perturbed_subject(ref, theta)
    np.testing.assert_allclose(calibration_parameters(moved, ref), theta, atol=1e-12)
    # The femur length is what it says, the hip centre moves with the sacrum unit's pose.
    assert moved.femur_length_r == pytest.approx(ref.femur_length_r + theta[NAMES.index("femur_length_r")])


def test_samples_moving_the_sacrum_unit_forward_give_that_sigma_on_pelvis_tx_only():
    """Monte Carlo samples whose only difference is the sacrum unit's position along the pelvis X,
    ±5 mm: with the pelvis level, the pelvis moves by the opposite, σ(pelvis_tx) = 5 mm exactly and
    no other pelvis coordinate moves (the hip centres follow the unit, the legs take the rest)."""
    ref = Subject()
    samples = []
    for dx in (-0.005, 0.005):
        s = copy.deepcopy(ref)
        s.units["sacrum"].segment_T_unit[0, 3] += dx
        s.hip_centre_r = s.hip_centre_r + [dx, 0, 0]  # where the hip is relative to the unit is unchanged
        s.hip_centre_l = s.hip_centre_l + [dx, 0, 0]
        samples.append(s)
    subject = _with_samples(ref, samples)
    C, source = calibration_covariance(subject)
    assert "Monte Carlo" in source
    assert C[NAMES.index("sacrum.position_x"), NAMES.index("sacrum.position_x")] == pytest.approx(25e-6)
    assert np.count_nonzero(np.abs(C) > 1e-15) == 1
    std = np.sqrt(np.diagonal(coordinate_covariance(subject, _posture()[None], C)[0]))
    assert std[CI["pelvis_tx"]] == pytest.approx(0.005, rel=1e-6)
    for name in ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_ty", "pelvis_tz"):
        assert std[CI[name]] < 1e-9


def test_a_sacrum_rotation_about_the_pelvis_z_gives_its_sigma_on_pelvis_tilt():
    subject = Subject()
    C = np.zeros((len(NAMES), len(NAMES)))
    C[NAMES.index("sacrum.rotation_z"), NAMES.index("sacrum.rotation_z")] = np.deg2rad(1.0) ** 2
    q = _posture()
    q[CI["pelvis_tilt"]] = q[CI["pelvis_list"]] = q[CI["pelvis_rotation"]] = 0.0
    std = np.sqrt(np.diagonal(coordinate_covariance(subject, q[None], C)[0]))
    assert np.rad2deg(std[CI["pelvis_tilt"]]) == pytest.approx(1.0, rel=1e-6)
    # The feet stay where their units are: the hips flex by as much, the rest barely moves.
    assert np.rad2deg(std[CI["hip_flexion_r"]]) == pytest.approx(1.0, rel=1e-3)
    assert np.rad2deg(std[CI["pelvis_list"]]) < 1e-6


def test_the_re_solve_matches_the_models_inverse_geometry():
    """For a correlated calibration covariance, the propagated σ is the spread of the full
    inverse geometry's solutions (scipy's least squares on the perturbed models)."""
    from gaitsam.calibration.uncertainty import principal_errors

    rng = np.random.default_rng(0)
    scale = np.r_[np.tile([np.deg2rad(1.0)] * 3 + [0.004] * 3, 3), [0.004] * 10]
    A = rng.normal(size=(len(NAMES), len(NAMES))) * scale[:, None]
    C = A @ A.T / len(NAMES)
    subject, q = Subject(), _posture(-30.0)
    cov = coordinate_covariance(subject, q[None], C)[0]
    Z = LowerLimbModel(subject).unit_poses(q)
    d = []
    for m in principal_errors(C)[::4]:  # a quarter of the directions: each has its own known answer
        qs = [LowerLimbModel(perturbed_subject(subject, s * m)).inverse_geometry(Z, q0=q) for s in (1, -1)]
        d.append(0.5 * (qs[0] - qs[1]))
    d = np.array(d)
    partial = coordinate_covariance(subject, q[None], sum(np.outer(m, m) for m in principal_errors(C)[::4]))[0]
    np.testing.assert_allclose(np.sqrt(np.diag(partial)), np.sqrt(np.diag(d.T @ d)), rtol=0.01, atol=1e-5)
    assert np.all(np.diag(cov) >= np.diag(partial) - 1e-12)  # the other directions add, never remove


def test_the_stage_adds_to_the_covariance_and_leaves_q_unchanged():
    ref = Subject()
    C = np.zeros((len(NAMES), len(NAMES)))
    C[NAMES.index("sacrum.position_x"), NAMES.index("sacrum.position_x")] = 0.004**2
    subject = copy.deepcopy(ref)
    subject.calibration_uncertainty = {"covariance": {"parameters": NAMES, "matrix": C.tolist()}}
    n = 25
    t = np.linspace(0.0, 2.4, n)
    q = np.tile(_posture(), (n, 1))
    q[:, CI["knee_angle_r"]] += np.deg2rad(20.0) * np.sin(2 * np.pi * t)
    q_cov = np.tile(np.eye(N_DOF) * 0.003**2, (n, 1, 1))
    traj = Trajectory(t=t, q=q.copy(), q_cov=q_cov.copy(), method="test")
    out, report = add_calibration_uncertainty(traj, subject, step_s=0.5)
    assert report["applied"] and report["frames_propagated"] == 6  # 0, 0.5, ... 2.0 and the last
    np.testing.assert_array_equal(out.q, q)
    std = out.q_std()
    np.testing.assert_allclose(std[:, CI["pelvis_tx"]], np.hypot(0.003, 0.004), rtol=1e-6)
    np.testing.assert_allclose(std[:, CI["pelvis_ty"]], 0.003, rtol=1e-6)


def test_old_subject_files_still_load_and_keep_the_estimators_bands(tmp_path):
    """A subject file without [calibration.uncertainty] loads; the stage says it has nothing to
    add.  One with the standard deviations only (before the covariance was written) gives a
    diagonal covariance of those."""
    doc = Subject().to_dict()
    assert "calibration" not in doc
    path = tmp_path / "old.toml"
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    old = Subject.load(path)
    assert old.calibration_uncertainty is None
    t = np.array([0.0, 0.1])
    traj = Trajectory(t=t, q=np.tile(_posture(), (2, 1)), q_cov=np.tile(np.eye(N_DOF) * 1e-4, (2, 1, 1)))
    out, report = add_calibration_uncertainty(traj, old)
    assert not report["applied"] and "no calibration uncertainty" in report["reason"]
    np.testing.assert_array_equal(out.q_cov, np.tile(np.eye(N_DOF) * 1e-4, (2, 1, 1)))

    stds = {u: {"rotation_std_deg": [0.5, 0.5, 0.5], "position_std_mm": [2.0, 3.0, 4.0]} for u in old.units}
    stds.update({f"hip_centre_{s}_std_mm": [6.0, 6.0, 6.0] for s in "rl"})
    stds.update({f"{g}_length_{s}_std_mm": 5.0 for s in "rl" for g in ("femur", "tibia")})
    doc["calibration"] = {"method": "anatomical", "uncertainty": {"samples": 50, **stds}}
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    C, source = calibration_covariance(Subject.load(path))
    assert "diagonal" in source
    assert C[NAMES.index("heel_l.position_z"), NAMES.index("heel_l.position_z")] == pytest.approx(16e-6)
    assert C[NAMES.index("sacrum.rotation_y"), NAMES.index("sacrum.rotation_y")] == pytest.approx(np.deg2rad(0.5) ** 2)
    assert np.count_nonzero(C - np.diag(np.diag(C))) == 0


def test_the_covariance_survives_the_subject_file(tmp_path):
    rng = np.random.default_rng(1)
    A = rng.normal(size=(len(NAMES), len(NAMES))) * 1e-3
    subject = Subject()
    subject.calibration_uncertainty = {"samples": 40, "covariance": {"parameters": NAMES, "matrix": (A @ A.T).tolist()}}
    back = Subject.load(subject.save(tmp_path / "s.toml"))
    np.testing.assert_allclose(calibration_covariance(back)[0], A @ A.T)
    back.calibration_uncertainty["covariance"]["parameters"] = NAMES[::-1]
    with pytest.raises(ValueError, match="recalibrate"):
        calibration_covariance(back)


def test_sampled_frames_and_interpolation():
    t = np.arange(0.0, 1.0, 0.01)
    idx = sample_frames(t, 0.25)
    np.testing.assert_allclose(t[idx], [0.0, 0.25, 0.5, 0.75, 0.99], atol=0.006)
    cov = np.stack([np.eye(2) * k for k in range(idx.size)])
    out = interpolate_covariance(t, t[idx], cov)
    assert out.shape == (t.size, 2, 2)
    np.testing.assert_allclose(out[idx], cov)
    mid = np.searchsorted(t, 0.125 - 1e-9)
    assert out[mid, 0, 0] == pytest.approx(0.5, abs=0.05)


def test_the_pipeline_adds_it_for_a_method_and_leaves_q_unchanged():
    """``pipeline.estimate`` on a simulated trial: without a recorded uncertainty (the preset's
    statistical calibration) the bands are the estimator's and the diagnostics say why; with one,
    q is the same to the bit and σ(pelvis_tx)² gains exactly the recorded sacrum-position variance."""
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.pipeline import estimate
    from gaitsam.sim.config import load_preset
    from gaitsam.sim.simulate import Simulator

    session = Simulator(load_preset("paper2021"), seed=1).simulate(1.5)
    plain = estimate(session, make_estimator("ekf-fs"))
    assert not plain.diagnostics["calibration_uncertainty"]["applied"]
    C = np.zeros((len(NAMES), len(NAMES)))
    C[NAMES.index("sacrum.position_x"), NAMES.index("sacrum.position_x")] = 0.004**2
    session.subject.calibration_uncertainty = {"covariance": {"parameters": NAMES, "matrix": C.tolist()}}
    calibrated = estimate(session, make_estimator("ekf-fs"))
    assert calibrated.diagnostics["calibration_uncertainty"]["applied"]
    np.testing.assert_array_equal(calibrated.q, plain.q)
    # The pelvis tilts and turns while walking: its X is not the world's, but the 4 mm offset in
    # its frame moves its origin by 4 mm in the world, spread over the three translations.
    j = [CI["pelvis_tx"], CI["pelvis_ty"], CI["pelvis_tz"]]
    added = calibrated.q_cov[:, j, j].sum(axis=1) - plain.q_cov[:, j, j].sum(axis=1)
    np.testing.assert_allclose(added, 0.004**2, rtol=1e-3)
    # Turned off (gaitsam run --no-calibration-bands), the bands are the estimator's alone.
    off = estimate(session, make_estimator("ekf-fs"), calibration_bands=False)
    assert not off.diagnostics["calibration_uncertainty"]["applied"]
    np.testing.assert_array_equal(off.q_cov, plain.q_cov)
    # Sized by the estimator's own response: EKF-FS follows the sacrum unit's pose, so a 4 mm offset
    # of it moves the pelvis by about as much as it moves inverse geometry's (scale near 1).
    own = estimate(session, make_estimator("ekf-fs"), calibration_response="estimator")
    report = own.diagnostics["calibration_uncertainty"]["estimator_response"]
    np.testing.assert_array_equal(own.q, plain.q)
    scale = np.array([report["scale"][n] for n in ("pelvis_tx", "pelvis_ty", "pelvis_tz")])
    added = own.q_cov[:, j, j] - plain.q_cov[:, j, j]
    np.testing.assert_allclose(
        added, (calibrated.q_cov[:, j, j] - plain.q_cov[:, j, j]) * scale**2, rtol=1e-6, atol=1e-12
    )
    assert report["samples"] == 4 and np.all((scale > 0.7) & (scale < 1.3))


def test_the_estimators_own_response_scales_the_bands():
    """An 'estimator' that is the model's full inverse geometry on fixed unit poses responds as the
    stage's re-solve does (scale 1); one that moves half as far (a prior holding it back) gets 0.5,
    and the stage's σ_cal is scaled by it."""
    from gaitsam.calibration.uncertainty import calibration_coordinate_covariance, estimator_response_scale

    rng = np.random.default_rng(4)
    scale = np.r_[np.tile([np.deg2rad(1.0)] * 3 + [0.004] * 3, 3), [0.004] * 10]
    A = rng.normal(size=(len(NAMES), len(NAMES))) * scale[:, None]
    C = A @ A.T / len(NAMES)
    subject = _with_samples(Subject(), [perturbed_subject(Subject(), A[:, i]) for i in range(len(NAMES))])
    t = np.array([0.0, 0.5, 1.0])
    q = np.array([_posture(k) for k in (-20.0, -35.0, -50.0)])
    Z = [LowerLimbModel(subject).unit_poses(qi) for qi in q]

    def geometry(moved, share=1.0):
        m = LowerLimbModel(moved)
        return t, np.array([qi + share * (m.inverse_geometry(z, q0=qi) - qi) for z, qi in zip(Z, q)])

    s, report = estimator_response_scale(subject, t, q, C, geometry, samples=3, step_s=0.5)
    assert report["samples"] == 3 and report["frames_compared"] == 3
    moving = np.array([CI[n] for n in ("pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_l")])
    np.testing.assert_allclose(s[moving], 1.0, rtol=0.03)
    half, _ = estimator_response_scale(subject, t, q, C, lambda m: geometry(m, 0.5), samples=3, step_s=0.5)
    np.testing.assert_allclose(half[moving], 0.5 * s[moving], rtol=1e-6)
    full, _ = calibration_coordinate_covariance(subject, t, q, step_s=0.5)
    scaled, rep = calibration_coordinate_covariance(
        subject, t, q, step_s=0.5, reestimate=lambda m: geometry(m, 0.5), response_samples=3
    )
    assert rep["response"].startswith("the estimator's")
    np.testing.assert_allclose(
        np.diagonal(scaled, axis1=1, axis2=2)[:, moving],
        (np.diagonal(full, axis1=1, axis2=2) * half**2)[:, moving],
        rtol=1e-9,
    )
