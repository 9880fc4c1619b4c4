"""Video decoding: timestamps, dropped frames, truncated and corrupt files, clear CLI errors."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from gaitsam.cli import main
from gaitsam.vision import Camera, VideoReader, VideoWarning, VideoWriter, VisionError, render_markers
from gaitsam.vision.video import dropped_frames, read_timestamps_csv, sidecar_path

SIZE = (320, 240)


def frame_image(k: int) -> np.ndarray:
    image = np.full((SIZE[1], SIZE[0], 3), 40, dtype=np.uint8)
    image[:, : 10 + 3 * k] = 200  # a bar whose width encodes the frame number
    return image


def write_video(path, n: int, times=None, drop=()):
    with VideoWriter(path, 60.0, SIZE) as video:
        for k in range(n):
            if k in drop:
                continue
            video.write(frame_image(k), t=None if times is None else times[k])
    return path


def bar_width(image: np.ndarray) -> int:
    row = image[SIZE[1] // 2, :, 0] if image.ndim == 3 else image[SIZE[1] // 2]
    return int(np.sum(row > 120))


def test_container_timestamps_and_frame_order(tmp_path):
    path = write_video(tmp_path / "cam.avi", 20)
    reader = VideoReader(path)
    frames = list(reader)
    assert reader.timestamp_source_ == "container"
    assert [f.index for f in frames] == list(range(20))
    np.testing.assert_allclose([f.t for f in frames], np.arange(20) / 60.0, atol=1e-6)
    assert [bar_width(f.image) for f in frames] == [10 + 3 * k for k in range(20)]
    assert not reader.truncated_ and reader.dropped_frames_ == []


def test_sidecar_timestamps_and_dropped_frames(tmp_path):
    times = 5.0 + np.arange(30) / 60.0 + np.random.default_rng(0).normal(0, 0.0005, 30)
    path = write_video(tmp_path / "cam.avi", 30, times=times, drop={10, 20, 21})
    assert sidecar_path(path).is_file()
    reader = VideoReader(path, gray=True)
    with pytest.warns(VideoWarning, match="3 dropped frame"):
        frames = list(reader)
    assert reader.timestamp_source_ == "sidecar"
    kept = [k for k in range(30) if k not in {10, 20, 21}]
    np.testing.assert_allclose([f.t for f in frames], times[kept])
    assert reader.dropped_frames_ == [(10, 1), (19, 2)]
    assert frames[0].image.ndim == 2


def test_dropped_frames_from_timestamps():
    t = np.array([0, 1, 2, 4, 5, 8]) / 60.0
    assert dropped_frames(t) == [(3, 1), (5, 2)]
    assert dropped_frames(t, fps=60.0) == [(3, 1), (5, 2)]
    assert dropped_frames(np.arange(10) / 60.0) == []


def test_bad_sidecar_names_the_line(tmp_path):
    bad = tmp_path / "cam.timestamps.csv"
    bad.write_text("frame,t\n0,0.0\n1,0.0333\n2,0.0166\n")
    with pytest.raises(VisionError, match=r"line 4: timestamps must increase"):
        read_timestamps_csv(bad)
    bad.write_text("frame,time\n0,0.0\n")
    with pytest.raises(VisionError, match="no 't' column"):
        read_timestamps_csv(bad)


def test_truncated_video_keeps_the_frames_read_and_says_so(tmp_path):
    path = write_video(tmp_path / "cam.avi", 40)
    data = path.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    reader = VideoReader(cut)
    with pytest.warns(VideoWarning, match="truncated"):
        frames = list(reader)
    assert reader.truncated_
    assert 5 < reader.frames_read_ < 40 == reader.frame_count
    # The frames kept are the real first frames, in order.
    assert [bar_width(f.image) for f in frames] == [10 + 3 * k for k in range(len(frames))]
    assert any("keeping those" in m for m in reader.messages_)


def test_corrupt_and_missing_videos_are_clear_errors(tmp_path):
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(os.urandom(50_000))
    with pytest.raises(VisionError, match="cannot be opened as a video"):
        VideoReader(garbage)
    with pytest.raises(VisionError, match="not found"):
        VideoReader(tmp_path / "absent.avi")


def test_video_writer_leaves_nothing_when_interrupted(tmp_path):
    path = tmp_path / "cam.avi"
    with pytest.raises(RuntimeError), VideoWriter(path, 60.0, SIZE) as video:
        video.write(frame_image(0))
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_cli_detect_errors(tmp_path, capsys):
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(os.urandom(50_000))
    bracelets = tmp_path / "bracelets.toml"
    bracelets.write_text('dictionary = "DICT_4X4_50"\n[units.sacrum]\ncentral = 0\n')
    camera = Camera.from_fov(SIZE, 60.0, name="cam1", w_T_camera=np.eye(4))
    camera.save(tmp_path / "cam1.yaml")
    args = ["detect", str(garbage), "--cameras", str(tmp_path / "cam1.yaml"), "--bracelets", str(bracelets)]
    assert main([*args, "--session", str(tmp_path / "s")]) == 2
    assert "cannot be opened as a video" in capsys.readouterr().err
    # A missing calibration.
    video = write_video(tmp_path / "cam.avi", 3)
    args = ["detect", str(video), "--cameras", str(tmp_path / "nope.yaml"), "--bracelets", str(bracelets)]
    assert main([*args, "--session", str(tmp_path / "s")]) == 2
    assert "camera calibration" in capsys.readouterr().err
    # A camera without extrinsics.
    Camera.from_fov(SIZE, 60.0, name="cam1").save(tmp_path / "intrinsics.yaml")
    args = ["detect", str(video), "--cameras", str(tmp_path / "intrinsics.yaml"), "--bracelets", str(bracelets)]
    assert main([*args, "--session", str(tmp_path / "s")]) == 2
    assert "gaitsam world-frame" in capsys.readouterr().err
    # An unknown dictionary in the bracelet file.
    bracelets.write_text('dictionary = "DICT_5X3_7"\n[units.sacrum]\ncentral = 0\n')
    args = ["detect", str(video), "--cameras", str(tmp_path / "cam1.yaml"), "--bracelets", str(bracelets)]
    assert main([*args, "--session", str(tmp_path / "s")]) == 2
    assert "unknown ArUco dictionary 'DICT_5X3_7'" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_cli_detect_on_a_truncated_video_keeps_what_was_read(tmp_path, capsys):
    camera = Camera.from_fov((640, 480), 60.0, name="cam1", w_T_camera=np.eye(4))
    camera.save(tmp_path / "cam1.yaml")
    marker = np.eye(4)
    marker[:3, :3] = np.diag([1.0, -1.0, -1.0])  # facing the camera
    marker[:3, 3] = [0.0, 0.0, 0.6]
    with VideoWriter(tmp_path / "cam.avi", 60.0, (640, 480)) as video:
        for _ in range(30):
            video.write(render_markers(camera, {0: marker}, 0.036, "DICT_4X4_50"))
    data = (tmp_path / "cam.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    bracelets = tmp_path / "bracelets.toml"
    bracelets.write_text('dictionary = "DICT_4X4_50"\n[units.sacrum]\ncentral = 0\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main(
            [
                "detect",
                str(tmp_path / "cut.avi"),
                "--cameras",
                str(tmp_path / "cam1.yaml"),
                "--bracelets",
                str(bracelets),
                "--session",
                str(tmp_path / "s"),
            ]
        )
    captured = capsys.readouterr()
    assert code == 0
    assert "truncated" in captured.err
    rows = (tmp_path / "s" / "markers.csv").read_text().splitlines()
    n_read = int(captured.out.split(" frames")[0].rsplit(" ", 1)[-1])
    assert 5 < n_read < 30
    assert len(rows) - 1 == n_read  # one row per decoded frame, none for the lost ones


def test_progress_bar_on_request(tmp_path, capsys):
    path = write_video(tmp_path / "cam.avi", 12)
    frames = list(VideoReader(path, progress=True))
    assert len(frames) == 12
    err = capsys.readouterr().err
    assert "cam.avi" in err and "12/12" in err
