"""Session: save → load round trip, validation of corrupt folders, streaming, summary, atomicity."""

from __future__ import annotations

import itertools
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaitsam import session_files
from gaitsam.conventions import MARKER_ROLES, UNIT_NAMES, matrix_to_quat
from gaitsam.io.tables import format_floats, read_csv, write_csv
from gaitsam.session import (
    CameraFrame,
    ImuSample,
    ImuStream,
    MarkerObservations,
    Session,
    SessionError,
    SessionTruth,
)
from gaitsam.subject import Subject

IMU_RATE = 100.0
CAMERA_RATE = 60.0
DURATION = 2.0
CAMERAS = ("cam_left", "cam_right")


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthetic_session(*, occlude_heel_l_from: float = 1.5, with_truth: bool = True) -> Session:
    """A small, fully known session: 2 s of 100 Hz IMU and 60 Hz two-camera markers.

    The left heel's markers are hidden from both cameras after ``occlude_heel_l_from``
    seconds, and its ``right`` marker is never seen by ``cam_right``, so occlusion has a
    known answer.
    """
    subject = Subject()
    rng = np.random.default_rng(7)
    imu = {}
    t_imu = np.arange(int(DURATION * IMU_RATE)) / IMU_RATE + 0.003
    for k, unit in enumerate(UNIT_NAMES):
        phase = 2 * np.pi * 1.0 * t_imu + k
        acc = np.column_stack([np.sin(phase), 9.81 + 2 * np.cos(phase), 0.3 * np.sin(2 * phase)])
        gyro = np.column_stack([0.5 * np.sin(phase), 3.0 * np.cos(phase), 0.1 * rng.standard_normal(t_imu.size)])
        imu[unit] = ImuStream(t_imu.copy(), acc, gyro)

    rows: dict[str, list] = {k: [] for k in ("t", "frame", "camera", "unit", "role", "marker_id", "R", "p")}
    n_frames = int(DURATION * CAMERA_RATE)
    for frame in range(n_frames):
        t = frame / CAMERA_RATE
        for camera in CAMERAS:
            for unit in UNIT_NAMES:
                if unit == "heel_l" and t >= occlude_heel_l_from:
                    continue
                for role in MARKER_ROLES:
                    if unit == "heel_l" and role == "right" and camera == "cam_right":
                        continue
                    rows["t"].append(t)
                    rows["frame"].append(frame)
                    rows["camera"].append(camera)
                    rows["unit"].append(unit)
                    rows["role"].append(role)
                    rows["marker_id"].append(subject.units[unit].marker_ids[role])
                    rows["R"].append(rotation_z(0.3 * np.sin(t) + 0.1 * len(rows["R"]) % 1.0))
                    rows["p"].append([t * 1.1, 1.0 - 0.1 * UNIT_NAMES.index(unit), 0.05 * MARKER_ROLES.index(role)])
    n = len(rows["t"])
    alt_position = np.array(rows["p"]) + 0.01
    alt_position[::3] = np.nan  # an ambiguity-free detection has no second solution
    corners = rng.uniform(0, 640, size=(n, 4, 2))
    corners[5] = np.nan
    markers = MarkerObservations(
        t=rows["t"],
        frame=rows["frame"],
        camera=rows["camera"],
        unit=rows["unit"],
        role=rows["role"],
        marker_id=rows["marker_id"],
        position=np.array(rows["p"]),
        quaternion=matrix_to_quat(np.array(rows["R"])),
        reproj_error=rng.uniform(0.1, 0.8, n),
        alt_position=alt_position,
        alt_quaternion=matrix_to_quat(np.array(rows["R"]) @ rotation_z(0.2)),
        alt_reproj_error=rng.uniform(0.5, 2.0, n),
        corners=corners,
    )
    truth = None
    if with_truth:
        t_q = np.arange(int(DURATION * IMU_RATE)) / IMU_RATE
        q = 0.2 * np.sin(np.outer(2 * np.pi * t_q, np.linspace(0.5, 1.5, 18)))
        true_subject = Subject(name="truth", femur_length_r=0.41)
        sensors = {"w_T_sacrum": np.tile(np.eye(4), (t_q.size, 1, 1)), "gyro_true_heel_r": imu["heel_r"].gyro}
        truth = SessionTruth(t=t_q, q=q, subject=true_subject, sensors=sensors)
    return Session(
        imu=imu,
        markers=markers,
        subject=subject,
        truth=truth,
        metadata={"name": "synthetic_walk", "description": "hand-built test session"},
        belt_speed=1.1,
        cameras={"cam_left": np.eye(4), "cam_right": None},
        imu_to_camera_offset=0.012,
    )


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return synthetic_session().save(tmp_path / "walk01")


# ---------------------------------------------------------------------------- round trip
def assert_same_markers(a: MarkerObservations, b: MarkerObservations) -> None:
    for name in MarkerObservations._COLUMNS:
        x, y = getattr(a, name), getattr(b, name)
        if x.dtype.kind in "fc":
            np.testing.assert_array_equal(x, y, err_msg=name)  # NaN == NaN here
        else:
            assert (x == y).all(), name


def assert_same_subject(a: Subject, b: Subject) -> None:
    # Subject stores poses as quaternions, so its matrices round-trip to float precision.
    assert a.name == b.name and list(a.units) == list(b.units)
    np.testing.assert_array_equal(a.hip_centre_r, b.hip_centre_r)
    assert a.femur_length_l == b.femur_length_l
    for unit in a.units:
        for attr in ("segment_T_unit", "unit_T_imu", "unit_T_left", "unit_T_right"):
            np.testing.assert_allclose(getattr(a.units[unit], attr), getattr(b.units[unit], attr), atol=1e-14)
        assert a.units[unit].marker_ids == b.units[unit].marker_ids


def test_save_load_round_trip_is_identical(saved: Path) -> None:
    original = synthetic_session()
    loaded = Session.load(saved)
    assert list(loaded.imu) == list(UNIT_NAMES)
    for unit in UNIT_NAMES:
        np.testing.assert_array_equal(loaded.imu[unit].t, original.imu[unit].t)
        np.testing.assert_array_equal(loaded.imu[unit].acc, original.imu[unit].acc)
        np.testing.assert_array_equal(loaded.imu[unit].gyro, original.imu[unit].gyro)
    assert_same_markers(loaded.markers, original.markers.sorted())
    assert loaded.belt_speed == 1.1
    assert loaded.imu_to_camera_offset == 0.012
    assert list(loaded.cameras) == list(CAMERAS)
    np.testing.assert_allclose(loaded.cameras["cam_left"], np.eye(4))
    assert loaded.cameras["cam_right"] is None
    assert loaded.metadata["name"] == "synthetic_walk"
    assert loaded.metadata["gaitsam_version"]
    assert_same_subject(loaded.subject, original.subject)
    # Truth: q through a .mot in degrees at 12 significant digits.
    assert loaded.truth is not None
    np.testing.assert_allclose(loaded.truth.t, original.truth.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(loaded.truth.q, original.truth.q, rtol=1e-10, atol=1e-12)
    assert loaded.truth.subject.femur_length_r == 0.41
    assert set(loaded.truth.sensors) == set(original.truth.sensors)
    for k, v in original.truth.sensors.items():
        np.testing.assert_array_equal(loaded.truth.sensors[k], v)


def test_saved_folder_is_the_documented_layout(saved: Path) -> None:
    names = sorted(str(p.relative_to(saved)) for p in saved.rglob("*") if p.is_file())
    assert names == [
        "imu_heel_l.csv",
        "imu_heel_r.csv",
        "imu_sacrum.csv",
        "markers.csv",
        "session.toml",
        "subject.toml",
        "truth/coordinates.mot",
        "truth/sensors.npz",
        "truth/subject.toml",
    ]
    assert (saved / "imu_sacrum.csv").read_text().splitlines()[0] == "t,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z"
    header = (saved / "markers.csv").read_text().splitlines()[0]
    assert header.startswith("t,frame,camera,unit,role,marker_id,px,py,pz,qw,qx,qy,qz,reproj_error,alt_px")
    assert header.endswith("c3x,c3y")
    toml = (saved / "session.toml").read_text()
    assert 'acc_units = "m/s^2"' in toml and 'gyro_units = "rad/s"' in toml


def test_session_without_truth_round_trips(tmp_path: Path) -> None:
    folder = synthetic_session(with_truth=False).save(tmp_path / "s")
    assert Session.load(folder).truth is None
    assert not (folder / "truth").exists()


# ---------------------------------------------------------------------------- streaming
def test_measurement_stream_merges_in_time_order_imu_first(saved: Path) -> None:
    session = Session.load(saved)
    items = list(session.measurement_stream())
    imu_items = [x for x in items if isinstance(x, ImuSample)]
    frames = [x for x in items if isinstance(x, CameraFrame)]
    assert len(imu_items) == sum(len(s) for s in session.imu.values())
    assert len(frames) == len(CAMERAS) * int(DURATION * CAMERA_RATE)
    times = [x.t for x in items]
    assert times == sorted(times)
    assert sum(len(f.observations) for f in frames) == len(session.markers)
    # Each frame holds one camera's rows of one capture, with their own timestamp.
    for f in frames[:20]:
        assert set(f.observations.camera) == {f.camera}
        assert np.all(f.observations.t == f.t)
        assert len(set(f.observations.frame.tolist())) == 1


def test_ties_put_imu_samples_before_camera_frames() -> None:
    session = synthetic_session()
    for unit in UNIT_NAMES:  # IMU on the camera grid: every camera frame time ties with IMU samples
        session.imu[unit].t = np.arange(len(session.imu[unit])) / CAMERA_RATE
    items = list(session.measurement_stream())
    for a, b in itertools.pairwise(items):
        if a.t == b.t and isinstance(a, CameraFrame):
            assert isinstance(b, CameraFrame), "an IMU sample came after a camera frame of the same time"
    first = items[:5]
    assert [type(x).__name__ for x in first] == ["ImuSample"] * 3 + ["CameraFrame"] * 2
    assert [x.unit for x in first[:3]] == list(UNIT_NAMES)


def test_marker_helpers() -> None:
    markers = synthetic_session().markers
    halves = MarkerObservations.concatenate([markers[: len(markers) // 2], markers[len(markers) // 2 :]])
    assert_same_markers(halves, markers)
    assert len(MarkerObservations.concatenate([])) == 0
    heel_l = markers.for_unit("heel_l")
    assert set(heel_l.unit) == {"heel_l"}
    assert heel_l.t.max() < 1.5
    assert markers.camera_names() == list(CAMERAS)
    poses = markers[:4].poses()
    assert poses.shape == (4, 4, 4)
    np.testing.assert_allclose(poses[:, :3, 3], markers.position[:4])


# ---------------------------------------------------------------------------- summary
def test_summary_rates_durations_gaps_and_occlusion(saved: Path) -> None:
    summary = Session.load(saved).summary()
    sacrum = summary["streams"]["imu_sacrum"]
    assert sacrum["rows"] == 200
    assert sacrum["rate_hz"] == pytest.approx(100.0)
    assert sacrum["duration_s"] == pytest.approx(1.99)
    assert sacrum["gaps"] == {"count": 0, "longest_s": 0.0}
    cam = summary["streams"]["markers"]["cameras"]["cam_left"]
    assert cam["frames"] == 120 and cam["rate_hz"] == pytest.approx(60.0)
    occ = summary["occlusion_percent"]
    assert occ["sacrum"]["any"] == 0.0
    # heel_l hidden from frame 90 (t = 1.5 s) to 119: 30 of 120 frames.
    assert occ["heel_l"]["any"] == pytest.approx(25.0)
    # its right marker is seen by cam_left only, so the same 25 %.
    assert occ["heel_l"]["right"] == pytest.approx(25.0)
    assert summary["truth"] is True
    assert summary["belt_speed"] == 1.1


def test_summary_counts_gaps() -> None:
    session = synthetic_session()
    keep = np.ones(len(session.imu["sacrum"]), bool)
    keep[50:60] = False  # 10 dropped samples: one 0.11 s interval
    s = session.imu["sacrum"]
    session.imu["sacrum"] = ImuStream(s.t[keep], s.acc[keep], s.gyro[keep])
    gaps = session.summary()["streams"]["imu_sacrum"]["gaps"]
    assert gaps["count"] == 1
    assert gaps["longest_s"] == pytest.approx(0.11)


# ---------------------------------------------------------------------------- validation
def edit_line(path: Path, line_number: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line_number - 1].split(",")
    fields[header.index(column)] = value
    lines[line_number - 1] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")


def load_error(folder: Path) -> str:
    with pytest.raises(SessionError) as info:
        Session.load(folder)
    return str(info.value)


def test_missing_column_names_file_and_header_line(saved: Path) -> None:
    path = saved / "imu_heel_r.csv"
    text = path.read_text().replace("gyro_z", "gyro_zz", 1)
    path.write_text(text)
    msg = load_error(saved)
    assert "imu_heel_r.csv: line 1: missing columns ['gyro_z']" in msg


def test_non_monotonic_and_duplicated_timestamps(saved: Path) -> None:
    path = saved / "imu_sacrum.csv"
    lines = path.read_text().splitlines()
    lines[10], lines[11] = lines[11], lines[10]  # rows on lines 11 and 12 swapped
    lines[40] = lines[39]  # line 41 repeats line 40
    path.write_text("\n".join(lines) + "\n")
    msg = load_error(saved)
    assert "imu_sacrum.csv: line 12: t goes back in time" in msg
    assert "imu_sacrum.csv: line 41: duplicated t" in msg


def test_nan_in_required_column(saved: Path) -> None:
    edit_line(saved / "imu_heel_l.csv", 30, "acc_y", "nan")
    edit_line(saved / "imu_heel_l.csv", 31, "gyro_x", "")
    edit_line(saved / "markers.csv", 7, "qw", "")
    msg = load_error(saved)
    assert "imu_heel_l.csv: line 30: acc is empty, NaN or infinite" in msg
    assert "imu_heel_l.csv: line 31: gyro is empty, NaN or infinite" in msg
    assert "markers.csv: line 7: quaternion is empty, NaN or infinite" in msg


def test_gyro_in_degrees_per_second_is_detected(tmp_path: Path) -> None:
    session = synthetic_session()
    session.imu["heel_r"].gyro = np.rad2deg(session.imu["heel_r"].gyro)
    with pytest.raises(SessionError, match=r"imu_heel_r.csv: line .*gyro looks like deg/s"):
        session.save(tmp_path / "s")  # save refuses what load would refuse
    folder = synthetic_session().save(tmp_path / "s")
    path = folder / "imu_heel_r.csv"
    lines = path.read_text().splitlines()
    for k in range(1, len(lines)):
        f = lines[k].split(",")
        lines[k] = ",".join(f[:4] + [repr(float(v) * 180 / np.pi) for v in f[4:]])
    path.write_text("\n".join(lines) + "\n")
    msg = load_error(folder)
    assert "imu_heel_r.csv: line" in msg and "gyro looks like deg/s" in msg and "pi/180" in msg


def test_acc_in_g_is_detected(saved: Path) -> None:
    path = saved / "imu_sacrum.csv"
    lines = path.read_text().splitlines()
    for k in range(1, len(lines)):
        f = lines[k].split(",")
        lines[k] = ",".join([f[0]] + [repr(float(v) / 9.81) for v in f[1:4]] + f[4:])
    path.write_text("\n".join(lines) + "\n")
    msg = load_error(saved)
    assert "imu_sacrum.csv: line" in msg and "acc looks like g" in msg


def test_unknown_unit_and_role_in_markers(saved: Path) -> None:
    edit_line(saved / "markers.csv", 4, "unit", "wrist")
    edit_line(saved / "markers.csv", 9, "role", "top")
    msg = load_error(saved)
    assert "markers.csv: line 4: unknown unit 'wrist'" in msg
    assert "markers.csv: line 9: unknown marker role 'top'" in msg


def test_unknown_unit_name_in_session_toml(saved: Path) -> None:
    path = saved / "session.toml"
    path.write_text(path.read_text().replace('"heel_l",', '"heel_l", "knee_r",'))
    msg = load_error(saved)
    assert "session.toml: [units] names: unknown unit 'knee_r'" in msg


def test_empty_stream(saved: Path) -> None:
    path = saved / "imu_heel_l.csv"
    path.write_text(path.read_text().splitlines()[0] + "\n")
    msg = load_error(saved)
    assert "imu_heel_l.csv: line 2: the stream is empty" in msg


def test_missing_listed_file(saved: Path) -> None:
    (saved / "imu_sacrum.csv").unlink()
    msg = load_error(saved)
    assert "imu_sacrum.csv: file not found" in msg


def test_bad_subject_file(saved: Path) -> None:
    path = saved / "subject.toml"
    path.write_text(path.read_text().replace("femur_length_r = 0.405", "femur_length_r = 40.5"))
    msg = load_error(saved)
    assert "subject.toml" in msg and "femur_length_r" in msg


def test_ragged_row_and_bad_number(saved: Path) -> None:
    path = saved / "markers.csv"
    lines = path.read_text().splitlines()
    lines[19] = lines[19] + ",extra"
    path.write_text("\n".join(lines) + "\n")
    edit_line(path, 25, "px", "1,5".replace(",", ";"))
    msg = load_error(saved)
    assert "markers.csv: line 20: wrong number of fields" in msg
    assert "markers.csv: line 25: column px is not a number" in msg


def test_duplicated_marker_in_one_frame(saved: Path) -> None:
    path = saved / "markers.csv"
    lines = path.read_text().splitlines()
    lines.insert(3, lines[2])  # line 4 repeats line 3
    path.write_text("\n".join(lines) + "\n")
    msg = load_error(saved)
    assert "markers.csv: line 4: camera 'cam_left' sees marker" in msg and "twice" in msg


def test_all_problems_of_a_file_are_collected(saved: Path) -> None:
    edit_line(saved / "imu_heel_l.csv", 30, "acc_y", "nan")
    edit_line(saved / "markers.csv", 4, "unit", "wrist")
    edit_line(saved / "markers.csv", 9, "role", "top")
    with pytest.raises(SessionError) as info:
        Session.load(saved)
    assert len(info.value.problems) == 3


# ---------------------------------------------------------------------------- atomicity
def test_failed_save_leaves_old_session_intact_and_nothing_complete(
    saved: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    before = {p.name: p.read_bytes() for p in saved.iterdir() if p.is_file()}
    changed = synthetic_session()
    changed.metadata["name"] = "changed"

    def crash(*args, **kwargs):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(session_files, "write_markers", crash)
    with pytest.raises(OSError, match="simulated"):
        changed.save(saved)
    after = {p.name: p.read_bytes() for p in saved.iterdir() if p.is_file()}
    assert after == before
    assert Session.load(saved).metadata["name"] == "synthetic_walk"
    siblings = [p for p in saved.parent.iterdir() if p != saved]
    assert siblings == []
    # A fresh folder that failed does not exist at all.
    with pytest.raises(OSError):
        changed.save(saved.parent / "new")
    assert not (saved.parent / "new").exists()


def test_save_overwrites_atomically(saved: Path) -> None:
    changed = synthetic_session()
    changed.metadata["name"] = "changed"
    changed.save(saved)
    assert Session.load(saved).metadata["name"] == "changed"
    assert sorted(p.name for p in saved.parent.iterdir()) == ["walk01"]


def test_user_built_folder_without_optional_tables(saved: Path, tmp_path: Path) -> None:
    folder = tmp_path / "minimal"
    shutil.copytree(saved, folder)
    shutil.rmtree(folder / "truth")
    (folder / "session.toml").write_text(
        '[session]\nname = "mine"\n\n[units]\nnames = ["sacrum", "heel_r", "heel_l"]\n'
    )
    session = Session.load(folder)
    assert session.truth is None and session.belt_speed is None and session.cameras == {}
    assert len(session.imu["sacrum"]) == 200


def test_the_documented_session_toml_loads(saved: Path, repo_root: Path) -> None:
    doc = (repo_root / "docs" / "file-formats.md").read_text()
    example = doc.split("### `session.toml`")[1].split("```toml")[1].split("```")[0]
    (saved / "session.toml").write_text(example)
    session = Session.load(saved)
    assert session.belt_speed == 1.1 and session.imu_to_camera_offset == 0.012
    np.testing.assert_allclose(session.cameras["cam_left"][:3, 3], [0.0, 1.2, -3.0])
    assert session.truth is not None


def test_marker_frame_consistency_checks(saved: Path) -> None:
    path = saved / "markers.csv"
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:]]
    col = {name: header.index(name) for name in header}
    # Line 3 belongs to frame 0 of cam_left but gets another time.
    rows[1][col["t"]] = "0.001"
    # The first cam_left row of frame 2 claims frame 1's capture index (a later row of an earlier frame).
    k = next(i for i, r in enumerate(rows) if r[col["frame"]] == "2" and r[col["camera"]] == "cam_left")
    rows[k][col["frame"]] = "1"
    path.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    msg = load_error(saved)
    assert f"markers.csv: lines 3, {k + 2}: camera 'cam_left': these rows have another t" in msg
    assert f"markers.csv: line {k + 2}: camera 'cam_left' sees marker 0 twice in frame 1" in msg


def test_markers_going_back_in_time_and_bad_quaternion(saved: Path) -> None:
    edit_line(saved / "markers.csv", 300, "t", "0.0")
    edit_line(saved / "markers.csv", 12, "qw", "0.5")
    msg = load_error(saved)
    assert "markers.csv: line 300: t goes back in time" in msg
    assert "markers.csv: line 12: quaternion (qw, qx, qy, qz) has norm" in msg


def test_undeclared_camera_and_wrong_marker_id(saved: Path) -> None:
    edit_line(saved / "markers.csv", 5, "camera", "cam_top")
    edit_line(saved / "markers.csv", 6, "marker_id", "42")
    msg = load_error(saved)
    assert "markers.csv: line 5: camera 'cam_top' is not declared in session.toml [cameras]" in msg
    assert "markers.csv: line 6: marker_id 42 does not match the subject's id" in msg


def test_free_acceleration_without_gravity_is_rejected(saved: Path) -> None:
    path = saved / "imu_heel_r.csv"
    lines = path.read_text().splitlines()
    for k in range(1, len(lines)):
        f = lines[k].split(",")
        lines[k] = ",".join([f[0], "0.01", "0.02", "-0.01", *f[4:]])
    path.write_text("\n".join(lines) + "\n")
    assert "gravity seems removed" in load_error(saved)


def test_declared_units_other_than_si_are_rejected(saved: Path) -> None:
    path = saved / "session.toml"
    path.write_text(path.read_text().replace('gyro_units = "rad/s"', 'gyro_units = "deg/s"'))
    assert "[streams] gyro_units = 'deg/s'; gaitsam sessions store rad/s" in load_error(saved)


def test_save_refuses_bad_truth_and_unsorted_markers_are_sorted(tmp_path: Path) -> None:
    session = synthetic_session()
    session.truth.q = session.truth.q[:, :17]
    with pytest.raises(SessionError, match="truth q has shape"):
        session.save(tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    session = synthetic_session(with_truth=False)
    session.markers = session.markers[::-1]  # any in-memory order is fine: the file is sorted
    loaded = Session.load(session.save(tmp_path / "ok"))
    assert np.all(np.diff(loaded.markers.t) >= 0)
    assert_same_markers(loaded.markers, synthetic_session().markers.sorted())


def test_bad_session_toml(saved: Path) -> None:
    path = saved / "session.toml"
    path.write_text("[session\nname = 1\n")
    assert "session.toml: not valid TOML" in load_error(saved)
    path.write_text('[units]\nnames = "sacrum"\n')
    assert "[units] names must be a list" in load_error(saved)
    path.unlink()
    assert "session.toml: not found" in load_error(saved)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=1, max_size=30))
def test_csv_float_text_reads_back_bit_identical(values: list[float]) -> None:
    # The session CSVs print floats with Python's shortest round-trip repr.
    # Read as text or as numbers while reading (number_columns), the same values come back.
    x = np.array(values)
    with tempfile.TemporaryDirectory() as tmp:
        path = write_csv(Path(tmp) / "x.csv", ["v"], [format_floats(x)])
        for number_columns in ((), ("v",)):
            problems: list[str] = []
            back = read_csv(path, number_columns=number_columns).float_column("v", required=True, problems=problems)
            assert problems == []
            np.testing.assert_array_equal(back, x)
            assert (np.signbit(back) == np.signbit(x)).all()
