"""The whole live chain over loopback LSL: ``gaitsam replay`` → ``gaitsam live`` → an LSL recorder.

A short simulated session is rendered to video once; the replay publishes its IMU
streams and frame triggers on an LSL configuration that stays on 127.0.0.1 (a private
session id, so other programs' streams are not seen); ``gaitsam live`` reads them,
detects the markers in the videos, records the session and publishes the estimates,
which a third process subscribes to as a lab recorder would.  Skipped where liblsl
cannot start.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from gaitsam.session import Session

pytestmark = pytest.mark.slow

GAITSAM = [sys.executable, "-c", "import sys; from gaitsam.cli import main; sys.exit(main(sys.argv[1:]))"]
SECONDS = 4.0


def _lsl_works(tmp_path: Path) -> str | None:
    """None when liblsl can publish and resolve a stream on loopback here; else why not."""
    from gaitsam.live.lsl import write_loopback_config

    cfg = write_loopback_config(tmp_path / "probe.cfg", f"gaitsam-probe-{os.getpid()}")
    probe = textwrap.dedent(
        """
        import pylsl
        outlet = pylsl.StreamOutlet(pylsl.StreamInfo("probe", "x", 1, 0, pylsl.cf_int32, "probe"))
        assert pylsl.resolve_byprop("name", "probe", 1, 5.0), "no stream resolved"
        """
    )
    env = {**os.environ, "LSLAPICFG": str(cfg)}
    try:
        done = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        return "liblsl did not resolve a loopback stream within 30 s"
    return None if done.returncode == 0 else f"liblsl cannot start here: {done.stderr.strip()[-300:]}"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A 4 s simulated session (ideal preset, cameras at 1280×720) with its videos."""
    from gaitsam.sim import load_preset
    from gaitsam.sim.simulate import Simulator
    from gaitsam.sim.video import write_session_videos

    root = tmp_path_factory.mktemp("live_lsl")
    reason = _lsl_works(root)
    if reason is not None:
        pytest.skip(reason)
    config = load_preset("ideal")
    cameras = [
        dataclasses.replace(c, image_size=(1280, 720), focal_px=c.focal_px * 1280 / c.image_size[0])
        for c in config.cameras
    ]
    simulator = Simulator(dataclasses.replace(config, cameras=cameras), seed=4)
    session = simulator.simulate(SECONDS, name="replayed")
    folder = session.save(root / "replayed")
    write_session_videos(simulator, session, folder)
    return folder


RECORDER = textwrap.dedent(
    """
    import json, sys, pylsl
    streams = pylsl.resolve_byprop("name", "gaitsam_coordinates", 1, 90.0)
    inlet = pylsl.StreamInlet(streams[0])  # one computer, one clock: no clock correction
    labels, ch = [], inlet.info().desc().child("channels").child("channel")
    while not ch.empty():
        labels.append(ch.child_value("label")); ch = ch.next_sibling()
    stamps, delays, first = [], [], None
    while True:
        sample, t = inlet.pull_sample(timeout=6.0 if stamps else 120.0)
        if sample is None:
            break
        stamps.append(t); delays.append(pylsl.local_clock() - t)
        first = first or sample
    json.dump({"labels": labels, "stamps": stamps, "delays": delays, "first": first}, open(sys.argv[1], "w"))
    """
)


def _start(args, log: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen(args, stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _stop(process: subprocess.Popen) -> None:
    """End a process this test started, and its children (its own process group)."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=10)


def _replay(rendered: Path, tmp: Path, env: dict, *extra: str) -> tuple[subprocess.Popen, Path, dict]:
    lab = tmp / "lab.toml"
    replay = _start(
        [*GAITSAM, "replay", str(rendered), "--lab-config", str(lab), "--loopback", "--live-out", str(tmp / "live"),
         "--log", str(tmp / "replay.json"), "--wait", "90", *extra],
        tmp / "replay.log",
        env,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not lab.is_file():
        assert replay.poll() is None, (tmp / "replay.log").read_text()
        assert time.monotonic() < deadline, "the replay wrote no lab config"
        time.sleep(0.1)
    api = lab.with_name("lab.lsl_api.cfg")
    return replay, lab, {**env, "LSLAPICFG": str(api)}


def test_replay_to_live_to_recorder_over_loopback_lsl(rendered, tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    replay, lab, lsl_env = _replay(rendered, tmp_path, env)
    processes = [replay]
    try:
        recorder = _start(
            [sys.executable, "-c", RECORDER, str(tmp_path / "recorded.json")], tmp_path / "rec.log", lsl_env
        )
        processes.append(recorder)
        live = _start(
            [*GAITSAM, "live", str(lab), "--no-view", "--results", str(tmp_path / "results")],
            tmp_path / "live.log",
            env,
        )
        processes.append(live)
        assert live.wait(timeout=240) == 0, (tmp_path / "live.log").read_text()[-3000:]
        assert replay.wait(timeout=60) == 0, (tmp_path / "replay.log").read_text()
        assert recorder.wait(timeout=60) == 0, (tmp_path / "rec.log").read_text()
    finally:
        for p in processes:
            _stop(p)
    published = json.loads((tmp_path / "replay.json").read_text())["published"]
    summary = json.loads((tmp_path / "live" / "live.json").read_text())
    streams = summary["sequencer"]["streams"]
    original = Session.load(rendered)
    # Every IMU sample published arrived, was recorded and reached the estimator in time order.
    recorded = Session.load(tmp_path / "live")
    for unit, stream in original.imu.items():
        c = streams[f"imu_{unit}"]
        assert c["received"] == published[unit] == len(stream) == len(recorded.imu[unit])
        assert c["rejected"] == 0 and c["released"] + c["late"] == c["received"]
        np.testing.assert_allclose(np.diff(recorded.imu[unit].t), np.diff(stream.t), atol=1e-9)
        np.testing.assert_array_equal(recorded.imu[unit].acc, stream.acc)
    # Every frame triggered was announced; each is estimated, late, skipped or had no marker: none vanished.
    for camera in original.cameras:
        c = streams[camera]
        assert c["announced"] == published[camera]
        assert c["received"] + c["skipped"] == c["announced"]
        assert c["released"] + c["late"] == c["received"]
    # The markers were detected in the videos: per detected frame, about as many as the simulator's own rows.
    # (How many frames are detected depends on the CPU left: a loaded machine skips frames, counted above.)
    detected = sum(streams[c]["received"] - streams[c]["empty"] for c in original.cameras)
    per_frame = len(original.markers) / sum(1 for _ in original.markers.frames())
    assert 0.7 * per_frame < len(recorded.markers) / detected <= 1.1 * per_frame
    # The estimates went out on LSL with their labels and the capture times as timestamps.
    got = json.loads((tmp_path / "recorded.json").read_text())
    assert got["labels"][:2] == ["pelvis_tilt", "pelvis_list"] and got["labels"][18] == "pelvis_tilt_std"
    assert len(got["stamps"]) == summary["estimates"]["filtered"] > 10
    assert np.all(np.diff(got["stamps"]) >= 0)
    assert np.isfinite(got["first"]).all()
    assert recorded.metadata["live_state"] == "complete"
    # The live estimate (written as a results folder) follows the replayed session's truth, in its time:
    # judged only when the machine kept up (a loaded machine skips frames, and the smoother then restarts).
    behind = sum(streams[c]["skipped"] for c in original.cameras) + summary["frames_not_estimated"]
    if behind or summary["estimator_restarts"]:
        pytest.skip(
            f"this machine did not keep up ({behind} frames skipped or not estimated, "
            f"{summary['estimator_restarts']} restarts): the accounting holds, the accuracy is not judged"
        )
    from gaitsam.conventions import ROTATION_INDICES
    from gaitsam.trajectory import Trajectory

    trajectory = Trajectory.load(tmp_path / "results" / "trajectory.npz")
    shift = recorded.metadata["lsl_t0"] - json.loads((tmp_path / "replay.json").read_text())["lsl_t0"]
    t_truth = trajectory.t + shift
    keep = (t_truth > original.truth.t[0] + 1.0) & (t_truth < original.truth.t[-1])
    truth = np.column_stack([np.interp(t_truth[keep], original.truth.t, q) for q in original.truth.q.T])
    rmsd = np.rad2deg(np.sqrt(np.mean((trajectory.q[keep] - truth) ** 2, axis=0)))[ROTATION_INDICES]
    print("live fixed-lag vs truth, mean joint-angle RMSD (deg):", rmsd.mean())
    assert keep.sum() > 100 and rmsd.mean() < 6.0


def test_live_ends_by_itself_when_a_replay_stops_before_its_videos_end(rendered, tmp_path):
    # The videos go on past --duration: the cameras' sources end when their trigger streams are gone.
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    replay, lab, _ = _replay(rendered, tmp_path, env, "--duration", "1.5")
    live = _start([*GAITSAM, "live", str(lab), "--no-view"], tmp_path / "live.log", env)
    try:
        assert replay.wait(timeout=120) == 0, (tmp_path / "replay.log").read_text()
        assert live.wait(timeout=60) == 0, (tmp_path / "live.log").read_text()[-3000:]
    finally:
        for p in (replay, live):
            _stop(p)
    assert "stopped: every source ended" in (tmp_path / "live.log").read_text()
    assert Session.load(tmp_path / "live").metadata["live_state"] == "complete"


def test_a_killed_live_run_leaves_a_session_that_info_accepts_and_the_batch_reprocesses(rendered, tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    replay, lab, _ = _replay(rendered, tmp_path, env)
    live = _start([*GAITSAM, "live", str(lab), "--no-view"], tmp_path / "live.log", env)
    folder = tmp_path / "live"
    try:
        deadline = time.monotonic() + 120
        while not (folder / "session.toml").is_file():
            assert live.poll() is None, (tmp_path / "live.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "no session.toml after 120 s"
            time.sleep(0.05)
        # A few seconds of streams on disk: waited for by what is written, not by the clock (on a loaded
        # machine the streams start late and few frames per second are detected).
        deadline = time.monotonic() + 120
        while not _recorded_enough(folder, imu_rows=60, marker_span_s=1.5):
            assert live.poll() is None, (tmp_path / "live.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "fewer than 60 IMU rows per unit or 1.5 s of camera frames after 120 s"
            time.sleep(0.2)
        os.kill(live.pid, signal.SIGKILL)  # no cleanup runs: what is on disk is what a crash leaves
        assert live.wait(timeout=10) == -signal.SIGKILL  # killed while it was still recording
        # The camera workers notice that their parent is gone and stop by themselves.
        deadline = time.monotonic() + 15
        while True:
            try:
                os.killpg(live.pid, 0)
            except ProcessLookupError:
                break
            assert time.monotonic() < deadline, "camera workers still running 15 s after their parent was killed"
            time.sleep(0.2)
    finally:
        _stop(live)
        _stop(replay)
    info = subprocess.run([*GAITSAM, "info", str(folder)], capture_output=True, text=True, timeout=120)
    assert info.returncode == 0, info.stdout + info.stderr
    session = Session.load(folder)
    assert session.metadata["live_state"] == "recording"  # it never ended cleanly, and says so
    assert min(len(s) for s in session.imu.values()) > 50 and len(session.markers) > 100
    run = subprocess.run(
        [*GAITSAM, "run", str(folder), "--method", "batch", "--out", str(tmp_path / "batch"), "--no-gait", "-q"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert (tmp_path / "batch" / "COMPLETE").is_file()


def _recorded_enough(folder: Path, *, imu_rows: int, marker_span_s: float) -> bool:
    """Whether the recorder has flushed this many rows of every IMU stream, and camera frames over this span."""

    def lines(path: Path) -> list[str]:
        try:
            return path.read_text(encoding="utf-8").splitlines()
        except OSError:
            return []

    imu = sorted(folder.glob("imu_*.csv"))
    if not imu or any(len(lines(p)) - 1 < imu_rows for p in imu):
        return False
    markers = [line for line in lines(folder / "markers.csv") if line.strip()]
    if len(markers) < 3:
        return False
    column = markers[0].split(",").index("t")
    try:
        span = float(markers[-2].split(",")[column]) - float(markers[1].split(",")[column])
    except (ValueError, IndexError):  # the last line may be half written
        return False
    return span >= marker_span_s
