"""Exports: C3D through ezc3d and TRC round trips, and the gait analysis reading them back."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam import pipeline
from gaitsam.cli import main as cli
from gaitsam.conventions import COORDINATE_INDEX, RAD2DEG
from gaitsam.io.c3d import read_c3d
from gaitsam.io.export import resample, virtual_markers, write_c3d
from gaitsam.io.trc import read_trc
from gaitsam.model import LowerLimbModel
from gaitsam.resources import data_path
from gaitsam.results import RunResults
from gaitsam.session import Session
from gaitsam.trajectory import Trajectory


@pytest.fixture(scope="module")
def results_folder(tmp_path_factory):
    """The sample's truth (6 s, 100 Hz) as a results folder with its gait events."""
    folder = data_path("sample/walk")
    session = Session.load(folder)
    keep = session.truth.t <= session.truth.t[0] + 6.0
    trajectory = Trajectory(t=session.truth.t[keep], q=session.truth.q[keep], method="truth")
    return pipeline.write(
        tmp_path_factory.mktemp("export") / "truth", trajectory, session, method="truth", session_folder=folder
    )


def test_c3d_round_trip_keeps_markers_angles_and_events(results_folder, tmp_path):
    res = RunResults.load(results_folder)
    subject = Session.load(data_path("sample/walk")).subject
    data = virtual_markers(res.trajectory, subject, res.events)
    path = write_c3d(tmp_path / "trial.c3d", data)
    back = read_c3d(path)
    assert back.point_rate == pytest.approx(100.0, rel=1e-6)
    assert back.n_frames == res.trajectory.t.size
    for name in ("sacrum_central", "heel_l_right", "RHEE", "PELA", "LFOP"):
        np.testing.assert_allclose(back.point(name), data.markers[name], atol=1e-6)  # mm as float32
        assert back.point_units[back.point_labels.index(name)] == "m"
    # Angles: Plug-in-Gait points in degrees, clinical signs (knee flexion positive).
    knee = back.point("RKneeAngles")
    assert back.point_units[back.point_labels.index("RKneeAngles")] == "deg"
    np.testing.assert_allclose(knee[:, 0], -res.trajectory.q[:, COORDINATE_INDEX["knee_angle_r"]] * RAD2DEG, atol=1e-4)
    assert knee[:, 0].max() > 40.0
    # A segment marker is 100 mm along its axis: the pelvis "A" point is the pelvis X axis.
    model = LowerLimbModel(subject)
    pelvis = model.frame_poses_batch(res.trajectory.q[:1], "pelvis")[0]
    np.testing.assert_allclose(back.point("PELA")[0] - back.point("PELO")[0], 0.1 * pelvis[:3, 0], atol=1e-6)
    # Events: every heel strike and toe-off, relative to the first sample (frame 1).
    t0 = res.trajectory.t[0]
    for kind, label in (("heel_strikes", "Foot Strike"), ("toe_offs", "Foot Off")):
        for side, word in (("r", "right"), ("l", "left")):
            np.testing.assert_allclose(back.events_of(label, word) + t0, res.events[kind][side], atol=1e-5)


def test_export_command_and_gait_reads_c3d_and_trc_back(results_folder, tmp_path, capsys):
    c3d, trc = tmp_path / "t.c3d", tmp_path / "t.trc"
    assert cli(["export", str(results_folder), "--c3d", str(c3d), "--trc", str(trc)]) == 0
    trial = read_trc(trc)
    assert {"RHEE", "LHEE", "SACR", "heel_r_central"} <= set(trial.markers)
    res = RunResults.load(results_folder)
    expected = {s: len(v) for s, v in res.events["strides"].items()}
    for path in (c3d, trc):
        out = tmp_path / f"gait_{path.suffix[1:]}"
        assert cli(["gait", str(path), "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert f"{expected['r']} right and {expected['l']} left strides" in printed, printed
    # An existing file is kept unless --overwrite.
    assert cli(["export", str(results_folder), "--c3d", str(c3d)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert cli(["export", str(results_folder), "--c3d", str(c3d), "--overwrite"]) == 0


def test_resample_is_linear_interpolation_on_a_regular_grid():
    t = np.array([0.0, 0.011, 0.019, 0.031, 0.040])
    q = np.zeros((5, 18))
    q[:, 3] = 2.0 * t
    out = resample(Trajectory(t=t, q=q), 100.0)
    np.testing.assert_allclose(out.t, [0.0, 0.01, 0.02, 0.03, 0.04])
    np.testing.assert_allclose(out.q[:, 3], 2.0 * out.t, atol=1e-12)
