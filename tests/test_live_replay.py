"""``simulate --video`` writes the videos that ``gaitsam replay`` plays; the replay's schedule and lab config."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.cli import main
from gaitsam.live.config import load_cameras, load_lab_config, session_header
from gaitsam.live.replay import ReplayError, ReplayPublisher
from gaitsam.session import Session


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "sim"
    assert (
        main(["simulate", "--preset", "ideal", "--duration", "0.25", "--seed", "3", "--video", "--out", str(out)]) == 0
    )
    return out


def test_simulate_video_writes_one_video_per_camera_with_its_times_and_calibration(simulated):
    from gaitsam.vision.video import VideoReader

    session = Session.load(simulated)
    videos = simulated / "videos"
    for name in session.cameras:
        reader = VideoReader(videos / f"{name}.avi")
        recorded = session.truth.sensors[f"camera__{name}__t_recorded"]
        times = [frame.t for frame in reader]
        np.testing.assert_allclose(times, recorded, atol=1e-9)
        assert (videos / f"{name}.yml").is_file()
    assert not any(p.name.startswith(".") for p in simulated.iterdir())  # no partial folder left


def test_simulate_video_never_replaces_videos(simulated, tmp_path):
    from gaitsam.io.atomic import OutputError
    from gaitsam.sim import Simulator, load_preset
    from gaitsam.sim.video import write_session_videos

    simulator = Simulator(load_preset("ideal"), seed=3)
    session = simulator.simulate(0.1)
    with pytest.raises(OutputError, match="does not replace videos"):
        write_session_videos(simulator, session, simulated)


def test_the_replay_publishes_every_sample_and_frame_in_time_order(simulated):
    publisher = ReplayPublisher(simulated)
    events = list(publisher._events())
    session = publisher.session
    times = [e[0] for e in events]
    assert times == sorted(times)
    for unit, stream in session.imu.items():
        mine = [e for e in events if e[1] == 0 and e[2] == unit]
        assert [e[0] for e in mine] == stream.t.tolist()
        np.testing.assert_array_equal([e[3] for e in mine], np.hstack([stream.acc, stream.gyro]))
    for name, camera in publisher.cameras.items():
        mine = [e for e in events if e[1] == 1 and e[2] == name]
        assert [e[3][0] for e in mine] == list(range(camera.t.size))  # the video's frame numbers
        assert [e[0] for e in mine] == camera.t.tolist()
    part = ReplayPublisher(simulated, start_s=0.1, duration_s=0.05)
    assert all(0.1 <= e[0] <= 0.15 for e in part._events())


def test_the_replays_lab_config_reads_back_as_the_session(simulated, tmp_path):
    publisher = ReplayPublisher(simulated)
    lab_path = publisher.write_lab_config(tmp_path / "lab.toml", session_out=tmp_path / "live", api_config=None)
    lab = load_lab_config(lab_path)
    assert lab.session_folder == (tmp_path / "live").resolve()
    assert {u: c.stream for u, c in lab.imu.items()} == {u: f"gaitsam_replay_imu_{u}" for u in publisher.session.imu}
    assert all(c.frame_stream == f"gaitsam_replay_frames_{n}" and c.is_file for n, c in lab.cameras.items())
    header = session_header(lab, load_cameras(lab))
    for name, pose in publisher.session.cameras.items():
        np.testing.assert_allclose(header.cameras[name], pose, atol=1e-12)
    assert header.belt_speed == publisher.session.belt_speed


def test_the_replay_replaces_only_a_lab_config_it_wrote(simulated, tmp_path, capsys):
    publisher = ReplayPublisher(simulated)
    ours = publisher.write_lab_config(tmp_path / "lab.toml", session_out=tmp_path / "live")
    again = publisher.write_lab_config(ours, session_out=tmp_path / "live2")  # its own: replaced
    assert load_lab_config(again).session_folder == (tmp_path / "live2").resolve()
    mine = tmp_path / "mylab.toml"
    mine.write_text("# the lab's own config\n[session]\n")
    with pytest.raises(ReplayError, match="not written by `gaitsam replay`"):
        publisher.write_lab_config(mine, session_out=tmp_path / "live")
    # The command refuses before it writes anything, the loopback lsl_api.cfg included.
    code = main(["replay", str(simulated), "--lab-config", str(mine), "--loopback", "--wait", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "mylab.toml" in err and "choose another --lab-config" in err, err
    assert mine.read_text() == "# the lab's own config\n[session]\n"
    assert not (tmp_path / "mylab.lsl_api.cfg").exists()
    # A missing session leaves nothing behind either.
    assert main(["replay", str(tmp_path / "nope"), "--lab-config", str(tmp_path / "l.toml"), "--loopback"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["lab.toml", "mylab.toml"])


def test_a_session_without_videos_cannot_be_replayed_with_cameras(tmp_path):
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"
    with pytest.raises(ReplayError, match=r"no video of camera 'cam0'.*simulate --video"):
        ReplayPublisher(sample)
    assert ReplayPublisher(sample, cameras=False).cameras == {}
