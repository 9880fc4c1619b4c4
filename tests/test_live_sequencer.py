"""The live sequencer puts measurements that arrive out of order back in the order of a recorded session."""

from __future__ import annotations

import heapq
from pathlib import Path

import numpy as np
import pytest

from gaitsam.live.sequencer import MeasurementSequencer
from gaitsam.session import CameraFrame, ImuSample, Session

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"


@pytest.fixture(scope="module")
def sample() -> Session:
    return Session.load(SAMPLE)


def _first_seconds(session: Session, seconds: float) -> list:
    t0 = min(float(s.t[0]) for s in session.imu.values())
    return [m for m in session.measurement_stream() if m.t < t0 + seconds]


def _arrivals(items: list, rng: np.random.Generator, *, detect_ms=(5.0, 25.0)) -> list[tuple[float, int, tuple]]:
    """``(arrival time, order, event)``: IMU samples within 2 ms, frames announced at once, detected later."""
    events = []
    for k, item in enumerate(items):
        if isinstance(item, ImuSample):
            events.append((item.t + rng.uniform(0.0, 0.002), k, ("imu", item)))
        else:
            events.append((item.t + 0.0005, k, ("captured", item)))
            events.append((item.t + 1e-3 * rng.uniform(*detect_ms), k, ("frame", item)))
    heapq.heapify(events)
    return [heapq.heappop(events) for _ in range(len(events))]


def _run(sequencer: MeasurementSequencer, arrivals, frame_index) -> list:
    out = []
    for now, _, (kind, item) in arrivals:
        if kind == "imu":
            sequencer.add_imu(item)
        elif kind == "captured":
            sequencer.announce_frame(item.camera, frame_index[id(item)], item.t)
        else:
            sequencer.add_frame(frame_index[id(item)], item)
        out += sequencer.release(now)
    return out + sequencer.flush()


def _sequencer(session: Session, **kwargs) -> MeasurementSequencer:
    return MeasurementSequencer(list(session.imu), session.markers.camera_names(), **kwargs)


def test_shuffled_arrivals_come_out_in_the_recorded_order(sample):
    items = _first_seconds(sample, 3.0)
    index = {id(m): k for k, m in enumerate(items)}
    rng = np.random.default_rng(3)
    arrivals = _arrivals(items, rng)
    # The arrival order really is shuffled: frames overtake each other and IMU samples overtake frames.
    arrival_order = [index[id(e[2][1])] for e in arrivals if e[2][0] != "captured"]
    assert arrival_order != sorted(arrival_order)
    sequencer = _sequencer(sample)
    released = _run(sequencer, arrivals, index)
    assert [id(m) for m in released] == [id(m) for m in items]
    counts = sequencer.summary()["streams"]
    assert all(c["late"] == 0 and c["rejected"] == 0 for c in counts.values())
    assert sum(c["released"] for c in counts.values()) == len(items)
    assert sequencer.events_["frames_before_imu"] == 0


def test_a_frame_detected_too_late_is_reported_late_and_the_rest_goes_on(sample):
    items = _first_seconds(sample, 1.0)
    index = {id(m): k for k, m in enumerate(items)}
    frames = [m for m in items if isinstance(m, CameraFrame)]
    slow = frames[20]
    arrivals = _arrivals(items, np.random.default_rng(5))
    # Its detection comes back 0.4 s after capture: beyond frame_wait_s = 0.25 s.
    arrivals = [(t + 0.4, k, e) if e == ("frame", slow) else (t, k, e) for t, k, e in arrivals]
    arrivals.sort(key=lambda a: (a[0], a[1]))
    sequencer = _sequencer(sample, frame_wait_s=0.25)
    released = _run(sequencer, arrivals, index)
    assert slow not in released
    assert [id(m) for m in released] == [id(m) for m in items if m is not slow]
    assert sequencer.counts_[slow.camera].late == 1
    assert sequencer.events_["frames_waited_out"] == 1
    # While it was pending (up to frame_wait_s), nothing after it was released.
    released_times = [m.t for m in released]
    assert released_times == sorted(released_times)


def test_duplicated_and_backward_imu_samples_are_rejected_and_counted(sample):
    stream = sample.imu["sacrum"]
    sequencer = MeasurementSequencer(["sacrum"], [])
    statuses = []
    for i in (0, 1, 2, 2, 1, 3):  # sample 2 repeated, then one going back
        statuses.append(sequencer.add_imu(ImuSample(float(stream.t[i]), "sacrum", stream.acc[i], stream.gyro[i])))
    assert statuses == ["ok", "ok", "ok", "rejected", "rejected", "ok"]
    released = sequencer.release(now=float(stream.t[3]) + 1.0)
    assert [m.t for m in released] == stream.t[[0, 1, 2, 3]].tolist()
    c = sequencer.counts_["imu_sacrum"]
    assert (c.received, c.rejected, c.released) == (6, 2, 4)


def test_gaps_count_the_missing_samples(sample):
    stream = sample.imu["heel_r"]
    sequencer = MeasurementSequencer(["heel_r"], [], imu_rate_hz={"heel_r": 100.0})
    keep = np.r_[0:10, 15:20, 21:30]  # 5 samples missing, then 1
    for i in keep:
        sequencer.add_imu(ImuSample(float(stream.t[i]), "heel_r", stream.acc[i], stream.gyro[i]))
    c = sequencer.counts_["imu_heel_r"]
    assert (c.gaps, c.missing) == (2, 6)


def test_a_silent_imu_stream_holds_frames_only_for_imu_wait(sample):
    items = [m for m in _first_seconds(sample, 1.0) if not (isinstance(m, ImuSample) and m.unit == "heel_l")]
    frame = next(m for m in items if isinstance(m, CameraFrame))
    sequencer = _sequencer(sample, imu_wait_s=0.05)
    for m in items:
        if isinstance(m, ImuSample):
            sequencer.add_imu(m)
    sequencer.announce_frame(frame.camera, 0, frame.t)
    sequencer.add_frame(0, frame)
    held = [m for m in sequencer.release(now=frame.t + 0.04) if isinstance(m, CameraFrame)]
    assert held == []  # heel_l might still deliver a sample before the frame
    released = [m for m in sequencer.release(now=frame.t + 0.06) if isinstance(m, CameraFrame)]
    assert released == [frame]
    assert sequencer.events_["frames_before_imu"] == 1


def test_frames_released_late_are_refused_after_the_fact(sample):
    frames = list(sample.markers.frames())[:4]
    sequencer = MeasurementSequencer([], sample.markers.camera_names(), reorder_guard_s=0.0)
    for k in (0, 2):
        sequencer.add_frame(k, frames[k])
    assert sequencer.release(now=frames[2].t + 1.0) == [frames[0], frames[2]]
    assert sequencer.add_frame(1, frames[1]) == "late"
    assert sequencer.add_frame(3, frames[3]) == "ok"
    assert sequencer.release(now=frames[3].t + 1.0) == [frames[3]]
