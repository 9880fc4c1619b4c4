"""End to end: a synthetic two-camera recording becomes a session's marker stream through the CLI.

Known marker poses (a heel unit moving along a known path) are rendered into two
videos with :mod:`gaitsam.vision.render`; the cameras are located from rendered
views of a floor marker with ``gaitsam world-frame``; ``gaitsam detect`` then
writes the session's marker stream, which must match the truth within the noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.cli import main
from gaitsam.conventions import GRAVITY_MAGNITUDE, MARKER_SIZE_M, pose_matrix
from gaitsam.session import ImuStream, MarkerObservations, Session
from gaitsam.subject import Subject, default_bracelet
from gaitsam.vision import Camera, VideoWriter, read_marker_csv, render_markers
from gaitsam.vision.render import look_at
from gaitsam.vision.world import R0_R_FLOOR_MARKER

DICT = "DICT_4X4_50"
FPS = 60.0
N_FRAMES = 60
IMAGE_SIZE = (1280, 720)
FLOOR_ID, FLOOR_SIZE, FLOOR_POSITION = 20, 0.25, np.array([-0.2, 0.0, 0.0])
# A marker facing backwards (towards cameras behind the subject): Z = −X, Y = up, X = +Z.
FACING_BACKWARDS = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def w_T_unit(t: float) -> np.ndarray:
    """The heel unit's known path: a forward–backward swing with a small rise and yaw."""
    p = [0.15 * np.sin(2 * np.pi * 0.8 * t), 0.30 + 0.03 * np.sin(2 * np.pi * 1.6 * t), 0.05]
    yaw = Rotation.from_euler("y", 15.0 * np.sin(2 * np.pi * 0.8 * t), degrees=True).as_matrix()
    return pose_matrix(yaw @ FACING_BACKWARDS, p)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recording")
    subject = Subject()
    unit = subject.units["heel_r"]
    # Side markers 5 cm from the central one: with the default 3.5 cm their white margins
    # would cut into the central marker's black border (see the report on issue 6).
    unit.unit_T_left, unit.unit_T_right = default_bracelet(side_offset=0.05)
    ids = {role: unit.marker_ids[role] for role in ("central", "left", "right")}
    lines = [f'dictionary = "{DICT}"', f"marker_size = {MARKER_SIZE_M}", "[units.heel_r]"]
    lines += [f"{role} = {marker_id}" for role, marker_id in ids.items()]
    (folder / "bracelets.toml").write_text("\n".join(lines) + "\n")

    rng = np.random.default_rng(7)
    truth_cameras = {
        "cam1": look_at([-1.6, 0.55, -0.35], [0.0, 0.25, 0.0]),
        "cam2": look_at([-1.6, 0.55, 0.45], [0.0, 0.25, 0.0]),
    }
    w_T_floor = pose_matrix(R0_R_FLOOR_MARKER, FLOOR_POSITION)
    times = np.arange(N_FRAMES) / FPS
    dropped = {"cam2": {30}}  # cam2 drops one frame: its sidecar shows the gap
    for name, w_T_camera in truth_cameras.items():
        truth = Camera.from_fov(IMAGE_SIZE, 60.0, name=name, w_T_camera=w_T_camera)
        intrinsics = Camera(truth.camera_matrix, truth.dist_coeffs, IMAGE_SIZE, name=name)
        intrinsics.save(folder / f"{name}.yaml")
        floor_image = render_markers(truth, {FLOOR_ID: w_T_floor}, FLOOR_SIZE, DICT, noise_std=2.0, rng=rng)
        with VideoWriter(folder / f"{name}_floor.avi", FPS, IMAGE_SIZE) as video:
            for _ in range(3):
                video.write(floor_image)
        with VideoWriter(folder / f"{name}.avi", FPS, IMAGE_SIZE) as video:
            for k, t in enumerate(times):
                if k in dropped.get(name, ()):
                    continue
                poses = {ids[role]: w_T_unit(t) @ unit.unit_T_marker(role) for role in ids}
                video.write(render_markers(truth, poses, MARKER_SIZE_M, DICT, noise_std=2.0, rng=rng), t=t)
    return folder, subject, ids, truth_cameras


def truth_marker_pose(subject: Subject, role: str, t: float) -> np.ndarray:
    """The true pose of ``role``'s marker (uses the recording's own bracelet geometry)."""
    return w_T_unit(t) @ subject.units["heel_r"].unit_T_marker(role)


def test_world_frame_cli_locates_both_cameras(recording, capsys):
    folder, _, _, truth_cameras = recording
    for name, w_T_camera in truth_cameras.items():
        code = main(
            [
                "world-frame",
                str(folder / f"{name}_floor.avi"),
                "--camera",
                str(folder / f"{name}.yaml"),
                "--floor-id",
                str(FLOOR_ID),
                "--floor-size",
                str(FLOOR_SIZE),
                "--floor-position",
                *map(str, FLOOR_POSITION),
                "--dictionary",
                DICT,
                "--overwrite",
                "--every",
                "1",
            ]
        )
        assert code == 0
        camera = Camera.load(folder / f"{name}.yaml")
        assert np.linalg.norm(camera.w_T_camera[:3, 3] - w_T_camera[:3, 3]) < 0.01
        R_err = Rotation.from_matrix(camera.w_T_camera[:3, :3].T @ w_T_camera[:3, :3]).magnitude()
        assert np.degrees(R_err) < 0.3
    assert "position std [mm]" in capsys.readouterr().out


def test_detect_cli_writes_a_marker_stream_matching_the_truth(recording, tmp_path, capsys):
    folder, subject, ids, _ = recording
    test_world_frame_cli_locates_both_cameras(recording, capsys)
    # An existing session (IMU streams at rest and a placeholder marker row) gets its marker stream replaced.
    t_imu = np.arange(0, 1.0, 0.01)
    rest = np.tile([0.0, GRAVITY_MAGNITUDE, 0.0], (t_imu.size, 1))
    imu = {u: ImuStream(t_imu, rest, np.zeros_like(rest)) for u in ("sacrum", "heel_r", "heel_l")}
    placeholder = MarkerObservations(
        t=[0.0], frame=[0], camera=["old"], unit=["sacrum"], role=["central"], marker_id=[0],
        position=[[0.0, 1.0, 0.0]], quaternion=[[1.0, 0.0, 0.0, 0.0]],
    )  # fmt: skip
    session_dir = tmp_path / "walk01"
    Session(imu=imu, markers=placeholder, subject=subject).save(session_dir)

    code = main(
        [
            "detect",
            str(folder / "cam1.avi"),
            str(folder / "cam2.avi"),
            "--cameras",
            str(folder / "cam1.yaml"),
            str(folder / "cam2.yaml"),
            "--bracelets",
            str(folder / "bracelets.toml"),
            "--session",
            str(session_dir),
            "--overwrite",
            "--no-progress",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "1 dropped frame(s)" in captured.err and "cam2.avi" in captured.err

    session = Session.load(session_dir)
    markers = session.markers
    assert set(markers.camera_names()) == {"cam1", "cam2"}
    assert "old" not in markers.camera_names()
    assert set(session.cameras) >= {"cam1", "cam2"}
    rows = read_marker_csv(session_dir / "markers.csv")
    assert len(rows["t"]) == len(markers)

    position_errors, angle_errors = [], []
    for i in range(len(markers)):
        assert markers.unit[i] == "heel_r" and markers.marker_id[i] == ids[markers.role[i]]
        truth = truth_marker_pose(subject, str(markers.role[i]), markers.t[i])
        position_errors.append(np.linalg.norm(markers.position[i] - truth[:3, 3]))
        # The estimators resolve the IPPE flip; here the nearer of the two solutions is scored.
        errs = []
        for q in (markers.quaternion[i], markers.alt_quaternion[i]):
            R = Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix()
            errs.append(np.degrees(Rotation.from_matrix(R.T @ truth[:3, :3]).magnitude()))
        angle_errors.append(min(errs))
    position_errors, angle_errors = np.array(position_errors), np.array(angle_errors)
    assert np.median(position_errors) < 0.005 and position_errors.max() < 0.02
    assert np.median(angle_errors) < 2.0 and angle_errors.max() < 6.0

    # Each camera saw the central marker in (nearly) every frame it recorded, at the sidecar's times.
    for camera, n_frames in (("cam1", N_FRAMES), ("cam2", N_FRAMES - 1)):
        central = markers.select((markers.camera == camera) & (markers.role == "central"))
        assert len(central) >= 0.9 * n_frames
        np.testing.assert_allclose(central.t * FPS, np.round(central.t * FPS), atol=1e-6)
    cam2 = markers.select((markers.camera == "cam2") & (markers.role == "central"))
    assert not np.any(np.isclose(cam2.t, 30 / FPS))  # the dropped frame has no row, nothing is invented


def test_roi_tracking_finds_the_same_markers_as_full_search(recording, capsys):
    """Searching only around the previous frame's markers loses nothing on this recording."""
    from gaitsam.vision import BraceletMap
    from gaitsam.vision.fusion import detect_video

    folder, _, _, truth_cameras = recording
    camera = Camera.load(folder / "cam1.yaml")
    camera.w_T_camera = truth_cameras["cam1"]
    bracelets = BraceletMap.load(folder / "bracelets.toml")
    full, _ = detect_video(folder / "cam1.avi", camera, bracelets, roi_tracking=False)
    tracked, report = detect_video(folder / "cam1.avi", camera, bracelets, roi_tracking=True)
    assert report.frames_read == N_FRAMES
    for (i_full, t_full, d_full), (i_tr, t_tr, d_tr) in zip(full, tracked, strict=True):
        assert (i_full, t_full) == (i_tr, t_tr)
        assert sorted(d.marker_id for d in d_full) == sorted(d.marker_id for d in d_tr)
        by_id = {d.marker_id: d for d in d_full}
        for d in d_tr:
            assert np.abs(d.corners - by_id[d.marker_id].corners).max() < 0.05


@pytest.mark.slow
def test_one_process_per_video_gives_the_same_stream(recording):
    from gaitsam.vision import BraceletMap
    from gaitsam.vision.fusion import detect_videos

    folder, _, _, truth_cameras = recording
    cameras = []
    for name, w_T_camera in truth_cameras.items():
        camera = Camera.load(folder / f"{name}.yaml")
        camera.w_T_camera = w_T_camera
        cameras.append(camera)
    bracelets = BraceletMap.load(folder / "bracelets.toml")
    videos = [folder / "cam1.avi", folder / "cam2.avi"]
    threads, _ = detect_videos(videos, cameras, bracelets, processes=False)
    processes, reports = detect_videos(videos, cameras, bracelets, processes=True)
    assert [r.frames_read for r in reports] == [N_FRAMES, N_FRAMES - 1]
    assert threads.to_csv() == processes.to_csv()
