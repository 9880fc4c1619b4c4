"""The live chain (recorder, sequencer, estimator) on shuffled arrivals equals the offline estimator on what it recorded."""

from __future__ import annotations

import heapq
from pathlib import Path

import numpy as np
import pytest

from gaitsam.conventions import ROTATION_INDICES
from gaitsam.estimators.registry import make_estimator
from gaitsam.live.estimation import LiveEstimator
from gaitsam.live.recorder import SessionRecorder
from gaitsam.live.runner import LiveChain
from gaitsam.live.sequencer import MeasurementSequencer
from gaitsam.session import CameraFrame, ImuSample, ImuStream, MarkerObservations, Session

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"
SECONDS = 1.0


@pytest.fixture(scope="module")
def sample() -> Session:
    return Session.load(SAMPLE)


def _header(session: Session) -> Session:
    return Session(
        imu={u: ImuStream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))) for u in session.imu},
        markers=MarkerObservations.empty(),
        subject=session.subject,
        metadata={"name": "live"},
        belt_speed=session.belt_speed,
        cameras=dict(session.cameras),
        imu_to_camera_offset=session.imu_to_camera_offset,
    )


def _live(sample: Session, folder: Path, method: str, rng: np.random.Generator, overrides=None):
    """Run the chain on the first seconds of ``sample``, arriving as a live system's would."""
    t_end = min(float(s.t[0]) for s in sample.imu.values()) + SECONDS
    items = [m for m in sample.measurement_stream() if m.t < t_end]
    events = []
    for k, item in enumerate(items):
        if isinstance(item, ImuSample):
            events.append((item.t + rng.uniform(0.0, 0.002), k, "imu", item))
        else:
            events.append((item.t + 0.0005, k, "captured", item))
            events.append((item.t + rng.uniform(0.004, 0.03), k, "frame", item))
    heapq.heapify(events)
    recorder = SessionRecorder(folder, _header(sample), flush_interval_s=0.1)
    header = recorder.header_as_recorded()
    chain = LiveChain(
        recorder,
        MeasurementSequencer(list(header.imu), list(header.cameras)),
        LiveEstimator(method, None, overrides, header),
    )
    released = []
    while events:
        now, k, kind, item = heapq.heappop(events)
        if kind == "imu":
            chain.imu(item)
        elif kind == "captured":
            chain.captured(item.camera, k, item.t)
        else:
            chain.frame(k, item)
        released += chain.release(now)
        chain.recorder.tick(now)
    released += chain.flush()
    chain.recorder.close({"live_state": "complete"}, {})
    return released, chain, items


def _offline(session: Session, method: str, overrides=None) -> list:
    overrides = dict(overrides or {})
    if method == "fixed-lag":
        overrides["online"] = {"filtered_std": True}
    online = make_estimator(method, None, overrides).online(session)
    out = []
    for m in session.measurement_stream():
        e = online.push(m)
        if e is not None:
            out.append(e)
    return out


def _compare(tmp_path, sample, method, overrides):
    released, chain, items = _live(sample, tmp_path / "live", method, np.random.default_rng(11), overrides)
    assert chain.errors == [] and chain.restarts == 0
    frames = [m for m in items if isinstance(m, CameraFrame)]
    got = [(r.frame.camera, r.frame.t) for r in released if r.frame is not None]
    assert got == [(f.camera, f.t) for f in frames]  # every frame, in time order
    live = [r.estimate for r in released if r.estimate is not None]
    offline = _offline(Session.load(tmp_path / "live"), method, overrides)
    assert len(live) == len(offline) > 50  # at least one per capture of the second
    np.testing.assert_allclose([e.t for e in live], [e.t for e in offline], atol=1e-12)
    stds = np.array([e.q_std for e in live])
    assert np.isfinite(stds).all() and (stds > 0).all()  # published beside q
    return np.array([e.q for e in live]), np.array([e.q for e in offline])


@pytest.mark.parametrize(
    ("method", "overrides"),
    [("ekf-ca", None), ("fixed-lag", {"mean_angle.enabled": False})],
)
def test_live_estimates_are_the_offline_estimators_on_the_recorded_session(tmp_path, sample, method, overrides):
    live, offline = _compare(tmp_path, sample, method, overrides)
    np.testing.assert_allclose(live, offline, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_the_live_smoother_is_within_two_tenths_of_a_degree_of_the_offline_one(tmp_path, sample):
    """With the c1 prior on, the one difference left: the online smoother scales it with the node rate it
    reads from the session's frames (116 Hz here), which a live session cannot know in advance (it
    assumes 60 Hz per camera)."""
    live, offline = _compare(tmp_path, sample, "fixed-lag", None)
    rmsd = np.rad2deg(np.sqrt(np.mean((live - offline) ** 2, axis=0)))[ROTATION_INDICES]
    assert 0 < rmsd.mean() < 0.2  # the target; measured 0.08 deg over 2.5 s, 0.11 deg over the first second


@pytest.mark.parametrize("failure", ["raises", "diverges"])
def test_a_failing_estimator_restarts_and_the_recording_goes_on(tmp_path, sample, failure):
    class Failing(LiveEstimator):
        pushes = 0

        def push(self, measurement):
            Failing.pushes += 1
            estimate = super().push(measurement)
            if Failing.pushes >= 400 and estimate is not None and Failing.pushes < 10_000:
                Failing.pushes = 10_000  # once
                if failure == "raises":
                    raise RuntimeError("indeterminate linear system (simulated)")
                estimate.q = estimate.q * 1e4  # a diverged filter
            return estimate

    header = _header(sample)
    chain = LiveChain(
        SessionRecorder(tmp_path / "live", header, flush_interval_s=0.0),
        MeasurementSequencer(list(header.imu), list(header.cameras), reorder_guard_s=0.0, imu_wait_s=0.0),
        Failing("ekf-ca", None, None, header),
    )
    t_end = min(float(s.t[0]) for s in sample.imu.values()) + 1.5
    released = []
    for k, m in enumerate(x for x in sample.measurement_stream() if x.t < t_end):
        if isinstance(m, CameraFrame):
            chain.frame(k, m)
        else:
            chain.imu(m)
        released += chain.release(m.t)
    released += chain.flush()
    chain.recorder.close({}, {})
    assert chain.restarts == 1
    assert ("simulated" if failure == "raises" else "implausible") in chain.errors[0]
    assert all(np.abs(r.estimate.q).max() < 10 for r in released if r.estimate is not None)  # never published
    estimates = [r.estimate for r in released if r.estimate is not None]
    assert len([e for e in estimates if e.t > estimates[-1].t - 0.5]) > 20  # estimating again after the restart
    trajectory = chain.estimator.finish()  # both streams' estimates, one after the other
    assert trajectory.diagnostics["segment_starts_s"].size == 2
    assert trajectory.t[0] == estimates[0].t and np.all(np.diff(trajectory.t) > 0)
    assert trajectory.t[-1] > estimates[-1].t - 0.1
    recorded = Session.load(tmp_path / "live")
    assert len(recorded.markers) == int(np.sum(sample.markers.t < t_end))


@pytest.mark.parametrize("method", ["ekf-ca", "fixed-lag"])
def test_frames_released_too_late_for_the_estimator_are_recorded_not_estimated(tmp_path, sample, method):
    header = _header(sample)
    chain = LiveChain(
        SessionRecorder(tmp_path / "live", header, flush_interval_s=0.0),
        MeasurementSequencer(list(header.imu), list(header.cameras), reorder_guard_s=0.0, imu_wait_s=0.0),
        LiveEstimator(method, None, None, header),
        max_estimate_age_s=0.25,
    )
    t_end = min(float(s.t[0]) for s in sample.imu.values()) + 1.0
    released = []
    for k, m in enumerate(x for x in sample.measurement_stream() if x.t < t_end):
        if isinstance(m, CameraFrame):
            chain.frame(k, m)
        else:
            chain.imu(m)
        # The loop runs 0.3 s behind in the second half second (a stalled machine).
        released += chain.release(m.t + (0.3 if m.t > t_end - 0.5 else 0.0))
    chain.recorder.close({}, {})
    frames = sum(1 for m in sample.markers.frames() if m.t < t_end)
    # Decided per capture, at its first frame: a capture across the stall's start is estimated whole.
    first_t: dict[int, float] = {}
    for m in sample.markers.frames():
        first_t.setdefault(int(m.observations.frame[0]), m.t)
    late = sum(
        1 for m in sample.markers.frames() if m.t < t_end and first_t[int(m.observations.frame[0])] > t_end - 0.5
    )
    assert chain.not_estimated == late
    assert len({r.frame.t for r in released if r.frame is not None}) == frames - late
    assert len(Session.load(tmp_path / "live").markers) == int(np.sum(sample.markers.t < t_end))
    # A loop that far behind restarts its estimator once and estimates nothing until it is back near
    # the present: the IMU samples that still reach the new stream open no node (an IMU-only node
    # costs a full update, and a loop that fell behind would never catch up).
    assert chain.catch_up_restarts == 1 and chain.restarts == 0
    trajectory = chain.estimator.finish()
    assert trajectory.t[-1] < t_end - 0.45
