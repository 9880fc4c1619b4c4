"""The calibration chain end to end on simulated recordings: gaitsam calibrate gives back the truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.cli import main
from gaitsam.sim.calibration_chain import record_calibration
from gaitsam.sim.config import load_preset
from gaitsam.sim.simulate import Simulator
from gaitsam.subject import Subject

pytestmark = pytest.mark.slow


def _angle(A, B) -> float:
    return float(np.rad2deg(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).magnitude()))


def test_noise_free_recordings_give_the_true_subject(tmp_path):
    """With the ideal preset (no marker, IMU, palpation or soft-tissue noise), feet flat and
    the functional hip centres, every calibrated quantity is the truth; the trial gets it."""
    cfg = load_preset("ideal")
    cfg.imu.stream = "raw"
    cfg.calibration_protocol = dataclasses.replace(
        cfg.calibration_protocol, bracelet_poses=15, wave_s=10.0, hip_motion_s=10.0, multipose_poses=10
    )
    sim = Simulator(cfg, seed=2)
    trial = sim.simulate(3.0)
    trial.save(tmp_path / "trial")
    rec = record_calibration(sim, trial, tmp_path / "rec")
    out = tmp_path / "cal"
    out.mkdir()
    units = []
    for unit in ("sacrum", "heel_r", "heel_l"):
        imu, u = out / f"imu_{unit}.toml", out / f"unit_{unit}.toml"
        assert main(["calibrate", "imu", str(rec.imu[unit]), "--unit", unit, "--out", str(imu)]) == 0
        argv = ["calibrate", "unit", "--unit", unit, "--dynamic", str(rec.wave[unit]), "--static"]
        assert main([*argv, str(rec.bracelet[unit]), "--imu", str(imu), "--out", str(u)]) == 0
        units.append(str(u))
    assert main(["calibrate", "wand", str(rec.wand_pivot), "--out", str(out / "wand.toml")]) == 0
    argv = ["calibrate", "subject", "--landmarks", str(rec.landmarks[0]), "--static", str(rec.static[0])]
    argv += ["--wand", str(out / "wand.toml"), "--units", *units, "--feet-flat", "--hjc", "functional"]
    argv += ["--hip-motion", str(rec.hip["r"]), str(rec.hip["l"]), "--uncertainty-samples", "10"]
    assert main([*argv, "--out", str(out / "subject.toml")]) == 0
    subject, truth = Subject.load(out / "subject.toml"), trial.truth.subject
    for unit, est in subject.units.items():
        tru = truth.units[unit]
        assert _angle(est.segment_T_unit, tru.segment_T_unit) < 0.2
        assert 1000 * np.linalg.norm(est.segment_T_unit[:3, 3] - tru.segment_T_unit[:3, 3]) < 2.0
        assert _angle(est.unit_T_imu, tru.unit_T_imu) < 0.2
        assert _angle(est.unit_T_left, tru.unit_T_left) < 0.2
        assert 1000 * np.linalg.norm(est.unit_T_left[:3, 3] - tru.unit_T_left[:3, 3]) < 0.5
    for side in ("r", "l"):
        # The hip centre where the estimator uses it: in the sacrum unit's frame.
        h_est, h_true = (
            (np.linalg.inv(s.units["sacrum"].segment_T_unit) @ np.r_[s.hip_centre(side), 1.0])[:3]
            for s in (subject, truth)
        )
        assert 1000 * np.linalg.norm(h_est - h_true) < 3.0
        assert 1000 * abs(subject.femur_length(side) - truth.femur_length(side)) < 3.0
        assert 1000 * abs(subject.tibia_length(side) - truth.tibia_length(side)) < 1.0
    argv = ["calibrate", "apply", str(tmp_path / "trial"), "--subject", str(out / "subject.toml")]
    argv += ["--units", *units, "--imu", *[str(out / f"imu_{u}.toml") for u in ("sacrum", "heel_r", "heel_l")]]
    assert main([*argv, "--out", str(tmp_path / "calibrated")]) == 0
    from gaitsam.session import Session

    applied = Session.load(tmp_path / "calibrated")
    assert applied.imu_to_camera_offset == pytest.approx(cfg.clock.imu_to_camera_offset, abs=0.001)
    truth_acc = trial.truth.sensors["heel_r__acc"]
    assert np.sqrt(np.mean((applied.imu["heel_r"].acc - truth_acc) ** 2)) < 0.02
    assert main([*argv, "--out", str(tmp_path / "calibrated")]) == 2  # never over what exists
    # The calibration's covariance travels with the subject into the calibrated trial, for its bands.
    from gaitsam.calibration.uncertainty import calibration_covariance, parameter_names

    C, source = calibration_covariance(applied.subject)
    assert "Monte Carlo" in source and C.shape == (len(parameter_names()),) * 2
    assert np.all(np.linalg.eigvalsh(C) > -1e-12)
    # Its diagonal is the standard deviations the file states beside it (rad and m against deg and mm).
    unc, names = applied.subject.calibration_uncertainty, parameter_names()
    for unit in ("sacrum", "heel_r", "heel_l"):
        rot = [np.sqrt(C[names.index(f"{unit}.rotation_{a}")][names.index(f"{unit}.rotation_{a}")]) for a in "xyz"]
        np.testing.assert_allclose(np.rad2deg(rot), unc[unit]["rotation_std_deg"], rtol=1e-6)
    k = names.index("femur_length_l")
    assert 1000 * np.sqrt(C[k, k]) == pytest.approx(unc["femur_length_l_std_mm"], rel=1e-6)
