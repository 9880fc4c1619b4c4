"""The live session recorder: whole pages on disk, a session that loads after a clean end and after a crash."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gaitsam.io.tables import read_csv
from gaitsam.live.recorder import (
    LATE_MARKERS_FILE,
    CaptureIndexer,
    PageAlignedAppender,
    SessionRecorder,
)
from gaitsam.session import CameraFrame, ImuStream, MarkerObservations, Session, SessionError

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"


@pytest.fixture(scope="module")
def sample() -> Session:
    return Session.load(SAMPLE)


def _header(session: Session) -> Session:
    empty = {u: ImuStream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))) for u in session.imu}
    return Session(
        imu=empty,
        markers=MarkerObservations.empty(),
        subject=session.subject,
        metadata={"name": "live", "description": "recorded by the test"},
        belt_speed=session.belt_speed,
        cameras=dict(session.cameras),
        imu_to_camera_offset=session.imu_to_camera_offset,
    )


def _record(recorder: SessionRecorder, session: Session, seconds: float, *, late_every: int = 0) -> int:
    """Feed the first ``seconds`` of ``session`` as the live loop would; returns the late frames."""
    t_end = min(float(s.t[0]) for s in session.imu.values()) + seconds
    late = 0
    held: CameraFrame | None = None
    clock = 0.0
    for k, item in enumerate(m for m in session.measurement_stream() if m.t < t_end):
        if isinstance(item, CameraFrame):
            if late_every and k % late_every == 0 and held is None:
                held = item  # delivered after the next frame: late
                continue
            recorder.add_frame(item)
            if held is not None:
                recorder.add_frame(held, late=True)
                held, late = None, late + 1
        else:
            recorder.add_imu(item.unit, item.t, item.acc, item.gyro)
        clock += 0.001
        recorder.tick(clock, {"recorded_live": True})
    return late


def test_every_write_ends_a_page_and_every_page_ends_a_line(tmp_path):
    path = tmp_path / "rows.csv"
    appender = PageAlignedAppender(path, "a,b,c", page_size=256)
    rows = [f"{i},{i * 0.5!r},{'x' * (i % 37)}" for i in range(200)]
    for i, row in enumerate(rows):
        appender.append(row)
        if i % 17 == 0:
            appender.flush()
            assert path.stat().st_size % 256 == 0
    appender.close()
    data = path.read_bytes()
    assert len(data) % 256 == 0
    pages = [data[k : k + 256] for k in range(0, len(data), 256)]
    assert all(page.endswith(b"\n") for page in pages)
    # A file cut at any page boundary (a kill inside a write, a power cut) holds whole rows only.
    for cut in range(256, len(data) + 1, 256):
        (tmp_path / "cut.csv").write_bytes(data[:cut])
        table = read_csv(tmp_path / "cut.csv")
        assert table.problems == []
        assert [",".join(r) for r in table.rows] == rows[: len(table.rows)]
    assert len(read_csv(path).rows) == len(rows)


def test_a_recorded_session_loads_with_the_streams_it_was_given(tmp_path, sample):
    folder = tmp_path / "live"
    recorder = SessionRecorder(folder, _header(sample), flush_interval_s=0.05, fsync_interval_s=0.2)
    _record(recorder, sample, 2.0)
    recorder.close({"recorded_live": True, "live_state": "complete"}, {"note": "test"})
    got = Session.load(folder)
    t_end = min(float(s.t[0]) for s in sample.imu.values()) + 2.0
    for unit, stream in sample.imu.items():
        keep = stream.t < t_end
        np.testing.assert_array_equal(got.imu[unit].t, stream.t[keep])
        np.testing.assert_array_equal(got.imu[unit].acc, stream.acc[keep])
        np.testing.assert_array_equal(got.imu[unit].gyro, stream.gyro[keep])
    want = sample.markers.select(sample.markers.t < t_end)
    np.testing.assert_array_equal(got.markers.t, want.t)
    np.testing.assert_array_equal(got.markers.position, want.position)
    np.testing.assert_array_equal(got.markers.alt_quaternion, want.alt_quaternion)
    np.testing.assert_array_equal(got.markers.corners, want.corners)
    assert got.metadata["live_state"] == "complete"
    assert got.cameras.keys() == sample.cameras.keys()
    assert got.imu_to_camera_offset == sample.imu_to_camera_offset
    # Captures are numbered in time order across cameras: 4 ms apart, the two cameras' frames are one capture.
    frame_t = {}
    for f, t in zip(got.markers.frame.tolist(), got.markers.t.tolist(), strict=True):
        frame_t.setdefault(f, t)
    assert list(frame_t) == sorted(frame_t) and list(frame_t.values()) == sorted(frame_t.values())
    # ... grouped as the simulator grouped them (its captures, less those no camera saw).
    assert np.array_equal(
        np.unique(got.markers.frame, return_inverse=True)[1], np.unique(want.frame, return_inverse=True)[1]
    )


def test_late_frames_are_kept_and_merged_in_time_order_at_the_end(tmp_path, sample):
    folder = tmp_path / "live"
    recorder = SessionRecorder(folder, _header(sample), flush_interval_s=0.05)
    late = _record(recorder, sample, 1.5, late_every=25)
    assert late > 3
    recorder.flush()
    assert len(read_csv(folder / LATE_MARKERS_FILE).rows) > 0
    recorder.close({"live_state": "complete"}, {})
    assert not (folder / LATE_MARKERS_FILE).exists()
    got = Session.load(folder)
    t_end = min(float(s.t[0]) for s in sample.imu.values()) + 1.5
    np.testing.assert_array_equal(got.markers.t, sample.markers.t[sample.markers.t < t_end])


def test_a_killed_recording_leaves_a_session_that_loads(tmp_path, sample):
    folder = tmp_path / "live"
    recorder = SessionRecorder(folder, _header(sample), flush_interval_s=0.05, fsync_interval_s=0.1)
    _record(recorder, sample, 1.0)
    # No close(): the process died.  What a power cut leaves is a page-aligned prefix of each file.
    assert recorder.session_written
    for name in ("imu_heel_r.csv", "markers.csv"):
        path = folder / name
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.truncate(size - (size // 4096 // 3) * 4096)
    got = Session.load(folder)
    assert got.metadata["recorded_live"] is True
    assert len(got.imu["heel_r"]) < len(got.imu["sacrum"])
    assert len(got.markers) > 0


def test_before_every_stream_has_rows_the_folder_is_not_yet_a_session(tmp_path, sample):
    folder = tmp_path / "live"
    recorder = SessionRecorder(folder, _header(sample), flush_interval_s=0.0)
    stream = sample.imu["sacrum"]
    recorder.add_imu("sacrum", float(stream.t[0]), stream.acc[0], stream.gyro[0])
    recorder.tick(1.0)
    recorder.tick(2.0)
    assert not recorder.session_written
    with pytest.raises(SessionError, match=r"session\.toml"):
        Session.load(folder)


def test_a_live_session_never_overwrites_a_folder(tmp_path, sample):
    (tmp_path / "live").mkdir()
    with pytest.raises(FileExistsError, match="new folder"):
        SessionRecorder(tmp_path / "live", _header(sample))


def test_captures_follow_time_across_cameras():
    index = CaptureIndexer(tolerance_s=0.002)  # synchronised cameras only
    frames = [("a", 0.000), ("b", 0.001), ("a", 0.0166), ("b", 0.0200), ("b", 0.0201), ("a", 0.0333)]
    assert [index(c, t) for c, t in frames] == [0, 0, 1, 2, 3, 4]
