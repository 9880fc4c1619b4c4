"""The lab config: what it says, and every mistake in it named with its field and fix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gaitsam.live.config import LabConfigError, load_cameras, load_lab_config, session_header
from gaitsam.session import Session
from gaitsam.vision.camera import Camera

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"


@pytest.fixture
def lab_files(tmp_path):
    session = Session.load(SAMPLE)
    session.subject.save(tmp_path / "subject.toml")
    K = np.array([[933.0, 0, 640], [0, 933.0, 360], [0, 0, 1]])
    Camera(K, image_size=(1280, 720), name="cam0", w_T_camera=session.cameras["cam0"]).save(tmp_path / "cam0.yml")
    Camera(K, image_size=(1280, 720), name="raw").save(tmp_path / "raw.yml")
    (tmp_path / "cam0.avi").write_bytes(b"")
    return tmp_path, session


GOOD = """
[session]
folder = "out/walk01"
subject = "subject.toml"
belt_speed = 1.1
imu_to_camera_offset = 0.015

[method]
name = "ekf-fs"
overrides = { stride_frequency_hz = 0.9 }

[imu.sacrum]
stream = "imu_sacrum"
acc_units = "g"
gyro_units = "deg/s"

[imu.heel_r]
stream = "imu_heel_r"
channels = [3, 4, 5, 0, 1, 2]

[cameras.cam0]
calibration = "cam0.yml"
source = "cam0.avi"
frame_stream = "cam0_frames"

[cameras.usb]
calibration = "cam0.yml"
source = 1
latency_s = 0.03

[timing]
imu_wait_s = 0.1
"""


def test_a_lab_config_reads_with_paths_from_its_folder(lab_files):
    folder, session = lab_files
    (folder / "lab.toml").write_text(GOOD)
    lab = load_lab_config(folder / "lab.toml")
    assert lab.session_folder == folder / "out" / "walk01" and lab.name == "walk01"
    assert lab.method == "ekf-fs" and lab.method_overrides == {"stride_frequency_hz": 0.9}
    assert lab.imu["sacrum"].acc_scale == pytest.approx(9.81) and lab.imu["sacrum"].gyro_scale == pytest.approx(
        np.pi / 180
    )
    assert lab.imu["heel_r"].channels == [3, 4, 5, 0, 1, 2]
    assert lab.cameras["cam0"].is_file and lab.cameras["cam0"].source == str(folder / "cam0.avi")
    assert not lab.cameras["usb"].is_file and lab.cameras["usb"].latency_s == 0.03
    assert lab.timing.imu_wait_s == 0.1 and lab.timing.frame_wait_s == 0.25
    header = session_header(lab, load_cameras(lab))
    assert list(header.imu) == ["sacrum", "heel_r"]  # gaitsam's unit order, only the configured units
    assert len(header.markers) == 0 and all(len(s) == 0 for s in header.imu.values())
    np.testing.assert_allclose(header.cameras["cam0"], session.cameras["cam0"])
    assert header.belt_speed == 1.1 and header.imu_to_camera_offset == 0.015
    assert load_lab_config(folder / "lab.toml", session_folder=folder / "other").session_folder == folder / "other"


def test_every_mistake_is_named_with_its_field(lab_files):
    folder, _ = lab_files
    (folder / "bad.toml").write_text(
        """
[session]
subject = "missing.toml"
colour = "red"

[method]
name = "batch"

[imu.knee]
stream = "x"

[imu.sacrum]
acc_units = "mg"
channels = [0, 1]

[imu.heel_r]
stream = 5

[cameras.cam0]
calibration = "cam0.yml"
source = true

[timing]
imu_wait_s = -1
"""
    )
    with pytest.raises(LabConfigError) as error:
        load_lab_config(folder / "bad.toml")
    problems = error.value.problems
    text = "\n".join(problems)
    for expected in (
        "[session] subject: " + str(folder / "missing.toml") + " not found",
        "[session]: unknown field(s) ['colour']",
        "[method] name: 'batch' has no online form",
        "[imu.knee]: unknown unit 'knee'",
        "[imu.sacrum] stream: missing",
        "[imu.sacrum] acc_units: 'mg'",
        "[imu.sacrum] channels: [0, 1]",
        "[cameras.cam0] source: True",
        "[timing] imu_wait_s: -1",
    ):
        assert expected in text, f"{expected!r} not reported in:\n{text}"
    assert all(p.startswith(str(folder / "bad.toml")) for p in problems)
    # A stream of the wrong type is one problem, not also "missing".
    heel = [p for p in problems if "[imu.heel_r] stream" in p]
    assert len(heel) == 1 and "give a string" in heel[0], heel


def test_a_camera_without_its_pose_in_r0_is_refused(lab_files):
    folder, _ = lab_files
    (folder / "lab.toml").write_text(
        '[session]\nsubject = "subject.toml"\n[imu.sacrum]\nstream = "s"\n[cameras.raw]\ncalibration = "raw.yml"\n'
        "source = 0\n"
    )
    with pytest.raises(LabConfigError, match=r"\[session\] folder: missing; give the session folder to write"):
        load_lab_config(folder / "lab.toml")
    lab = load_lab_config(folder / "lab.toml", session_folder=folder / "walk")
    with pytest.raises(LabConfigError, match=r"no pose in R0.*gaitsam world-frame"):
        load_cameras(lab)


def test_not_valid_toml_names_the_file(tmp_path):
    (tmp_path / "lab.toml").write_text("[session\n")
    with pytest.raises(LabConfigError, match=r"lab\.toml: not valid TOML"):
        load_lab_config(tmp_path / "lab.toml")
