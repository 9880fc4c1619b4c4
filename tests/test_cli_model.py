from __future__ import annotations

import numpy as np
import pinocchio as pin

from gaitsam.cli import main
from gaitsam.subject import Subject


def test_model_command_prints_and_writes_urdf(tmp_path, capsys):
    subject_path = Subject(name="S2", femur_length_l=0.38).save(tmp_path / "s.toml")
    urdf = tmp_path / "s.urdf"
    assert main(["model", "--subject", str(subject_path), "--urdf", str(urdf)]) == 0
    out = capsys.readouterr().out
    assert "knee_angle_r" in out and "nq = nv = 18" in out
    m = pin.buildModelFromUrdf(str(urdf))
    d = m.createData()
    pin.framesForwardKinematics(m, d, np.zeros(m.nq))
    hip = d.oMf[m.getFrameId("hip_centre_l")].translation
    knee = d.oMf[m.getFrameId("knee_centre_l")].translation
    assert np.linalg.norm(hip - knee) == np.float64(0.38) or abs(np.linalg.norm(hip - knee) - 0.38) < 1e-9


def test_model_command_reports_a_bad_subject(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n")
    assert main(["model", "--subject", str(bad)]) == 2
    assert "bad.toml" in capsys.readouterr().err
