"""Sessions from recordings: the shipped sample inputs of every calibration step and of the import."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from gaitsam.cli import main as cli
from gaitsam.conventions import pose_from_position_quat
from gaitsam.recordings import ColumnMapping, ImportRecipe, RecordingError, read_imu_log
from gaitsam.resources import data_path
from gaitsam.session import Session
from gaitsam.subject import Subject


def _angle_deg(A, B) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def test_calibration_samples_give_back_the_simulated_truth(tmp_path):
    root = data_path("calibration")
    out = tmp_path / "imu.toml"
    assert cli(["calibrate", "imu", str(root / "imu_multipose.csv"), "--out", str(out)]) == 0
    assert tomllib.loads(out.read_text())["quality"]["static_intervals"] == 10

    unit = root / "unit_heel_r"
    out = tmp_path / "unit.toml"
    args = ["calibrate", "unit", "--unit", "heel_r", "--dynamic", str(unit / "wave"), "--static", str(unit / "static")]
    assert cli([*args, "--out", str(out)]) == 0
    doc, truth = tomllib.loads(out.read_text()), tomllib.loads((unit / "truth.toml").read_text())
    assert doc["imu_to_camera_offset_s"] == pytest.approx(truth["imu_to_camera_offset_s"], abs=0.002)
    T = pose_from_position_quat(doc["unit_T_imu"]["position"], doc["unit_T_imu"]["quaternion"])
    assert _angle_deg(T[:3, :3], np.array(truth["v_R_imu"])) < 0.5

    subject = root / "subject"
    out = tmp_path / "subject.toml"
    args = ["calibrate", "subject", "--landmarks", str(subject / "landmarks.csv"), "--static", str(subject / "static")]
    assert cli([*args, "--out", str(out)]) == 0
    truth = tomllib.loads((subject / "truth.toml").read_text())
    assert Subject.load(out).femur_length_r == pytest.approx(truth["femur_length_r"], abs=0.005)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    out = tmp_path_factory.mktemp("import") / "trial"
    assert cli(["import-session", str(data_path("import/session_import.toml")), "--out", str(out)]) == 0
    return out


def test_import_builds_a_valid_session_on_the_camera_clock(imported):
    folder = data_path("import")
    expected = tomllib.loads((folder / "expected.toml").read_text())
    session = Session.load(imported)
    assert session.imu_to_camera_offset == 0.0  # applied at import
    mapping = ColumnMapping.load(folder / "imu_columns.toml")
    for unit in ("sacrum", "heel_r", "heel_l"):
        t_raw, acc, gyro = read_imu_log(folder / "raw" / f"imu_{unit}.csv", mapping)
        stream = session.imu[unit]
        assert len(stream) == expected["imu_samples"][unit]
        np.testing.assert_allclose(stream.t, t_raw + expected["imu_to_camera_offset_s"], atol=1e-9)
        np.testing.assert_allclose(stream.acc, acc, atol=1e-5)
        # The log's first row, in ms, g and deg/s, read as s, m/s^2 and rad/s.
        first = (folder / "raw" / f"imu_{unit}.csv").read_text().splitlines()[2].split(";")
        assert t_raw[0] == pytest.approx(float(first[0]) / 1000.0)
        assert acc[0, 0] == pytest.approx(float(first[1]) * 9.81)
        assert gyro[0, 2] == pytest.approx(np.deg2rad(float(first[6])))
    assert session.metadata["imu_clock_offsets_applied_s"]["heel_r"] == pytest.approx(
        expected["imu_to_camera_offset_s"]
    )
    # Both cameras, with their poses from the camera files, saw every unit.
    assert set(session.markers.camera_names()) == {"cam0", "cam1"}
    assert all(T is not None for T in session.cameras.values())
    assert set(np.unique(session.markers.unit)) == {"sacrum", "heel_r", "heel_l"}


def test_imported_markers_agree_with_the_cameras_model(imported):
    """The sacrum's markers seen by the two cameras at the same capture agree to a few cm (monocular depth)."""
    obs = Session.load(imported).markers
    sel = (obs.unit == "sacrum") & (obs.role == "central")
    a, b = obs.select(sel & (obs.camera == "cam0")), obs.select(sel & (obs.camera == "cam1"))
    common = np.intersect1d(a.frame, b.frame)
    assert common.size > 20
    pa = a.position[np.searchsorted(a.frame, common)]
    pb = b.position[np.searchsorted(b.frame, common)]
    assert np.median(np.linalg.norm(pa - pb, axis=1)) < 0.05


def test_import_refuses_bad_inputs_naming_the_file_and_field(tmp_path):
    folder = data_path("import")
    mapping = tmp_path / "columns.toml"
    text = (folder / "imu_columns.toml").read_text().replace('acc = "g"', 'acc = "G"').replace('"ax_g"', '"acc_x"')
    mapping.write_text(text)
    with pytest.raises(RecordingError) as e:
        ColumnMapping.load(mapping)
    assert "units.acc = 'G'" in str(e.value)
    mapping.write_text((folder / "imu_columns.toml").read_text().replace('"ax_g"', '"acc_x"'))
    with pytest.raises(RecordingError) as e:
        read_imu_log(folder / "raw" / "imu_sacrum.csv", ColumnMapping.load(mapping))
    assert "acc_x = 'acc_x'" in str(e.value) and "imu_sacrum.csv" in str(e.value)
    recipe = tmp_path / "recipe.toml"
    recipe.write_text('[session]\nsubject = "nowhere.toml"\n[imu.files]\nsacrum = "raw.csv"\n[cameras]\n')
    with pytest.raises(RecordingError) as e:
        ImportRecipe.load(recipe)
    problems = "\n".join(e.value.problems)
    assert "nowhere.toml" in problems and "raw.csv" in problems and "no videos" in problems


def test_import_keeps_a_folder_it_did_not_write(tmp_path, capsys):
    out = tmp_path / "trial"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert cli(["import-session", str(data_path("import/session_import.toml")), "--out", str(out), "--overwrite"]) == 2
    assert "notes.txt" in capsys.readouterr().err or (out / "notes.txt").read_text() == "mine"
    assert (out / "notes.txt").read_text() == "mine"


def test_world_frame_sample_locates_the_import_cameras(tmp_path):
    """The floor-marker views of data/calibration/world_frame give the poses data/import's cameras hold."""
    from gaitsam.vision.camera import Camera

    folder = data_path("calibration/world_frame")
    truth = tomllib.loads((folder / "truth.toml").read_text())
    for name in ("cam0", "cam1"):
        out = tmp_path / f"{name}.yml"
        argv = ["world-frame", str(folder / f"floor_{name}.jpg"), "--camera", str(folder / f"{name}_intrinsics.yml")]
        argv += ["--floor-id", str(truth["floor_id"]), "--floor-size", str(truth["floor_size_m"])]
        argv += ["--floor-position", *map(str, truth["floor_position"]), "--out", str(out)]
        assert cli(argv) == 0
        found, expected = Camera.load(out).w_T_camera, Camera.load(data_path(f"import/{name}.yml")).w_T_camera
        assert np.linalg.norm(found[:3, 3] - expected[:3, 3]) < 0.01
        assert _angle_deg(found[:3, :3], expected[:3, :3]) < 0.5
