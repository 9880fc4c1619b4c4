"""A live loop behind the present: the estimator calls recorded live, replayed; the catch-up that does not diverge.

``tests/fixtures/live/catch_up_divergence`` is 1.7 s of a live replay of paper2021 seed 1
(``scripts/bench_live.py run --record-calls``, key ``h30_calls_120s``, a loaded machine), cut
from a restart of the estimator to the push whose estimate was implausible: the measurements
in the order the live loop pushed them, the 94 frames it skipped to catch up, and when it did
each.  (The first cut, 1 s at 100.2 s, stopped diverging with main's ebfcb0a, the built-in
factors relinearised; this one, and the whole 120 s, still diverge with it.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gaitsam.live.calls import CallRecorder, RecordingEstimator, load_segment, read_calls, replay_calls
from gaitsam.live.estimation import LiveEstimator
from gaitsam.live.recorder import SessionRecorder
from gaitsam.live.runner import LiveChain, plausible
from gaitsam.live.sequencer import MeasurementSequencer
from gaitsam.session import CameraFrame

SEGMENT = Path(__file__).resolve().parent / "fixtures" / "live" / "catch_up_divergence"


@pytest.fixture(scope="module")
def segment():
    return load_segment(SEGMENT)


def _less_behind(records, most: float = 0.9):
    """The records as a loop behind by at most ``most`` seconds would have released them (ages scaled)."""
    scale = most / max(r[1] - r[2].t for r in records)
    return [(r[0], r[2].t + scale * (r[1] - r[2].t), *r[2:]) for r in records]


def test_the_recorded_calls_diverge_again_on_a_fresh_estimator(segment):
    header, records = segment
    replayed = replay_calls(header, records)
    # Live, the last push was implausible (replayed with the code of the live run, it was the only one,
    # bit for bit).  Later changes of the smoother move the point where it goes wrong, not that it does:
    # should it ever stay plausible here, the smoother has learnt to go on across skipped frames, and
    # LiveChain could tell it again which frames it skips.
    assert replayed.implausible and replayed.errors == []
    first_skip = next(i for i, r in enumerate(records) if r[0] == "skip")
    assert replayed.implausible[0][0] > first_skip
    skipped = [r for r in records if r[0] == "skip"]
    assert len(skipped) > 20  # a loop catching up: frames skipped with LiveEstimator.skip


def _chain_run(tmp_path, header, records, **timing):
    """The segment's measurements through the live chain, released when the live loop released them."""
    session = header["session"]
    recorder = SessionRecorder(tmp_path, session, flush_interval_s=0.0)
    calls = tmp_path.with_suffix(".calls")
    estimator = RecordingEstimator(
        LiveEstimator(header["method"], None, None, recorder.header_as_recorded()),
        CallRecorder(calls, header, clock=lambda: 0.0),
    )
    chain = LiveChain(
        recorder,
        MeasurementSequencer(list(session.imu), list(session.cameras), reorder_guard_s=0.0, imu_wait_s=0.0),
        estimator,
        **timing,
    )
    released = []
    for k, (_, now, m, *_) in enumerate(records):
        if isinstance(m, CameraFrame):
            chain.frame(k, m)
        else:
            chain.imu(m)
        released += chain.release(now)
    released += chain.flush()
    estimator.finish()
    recorder.close({}, {})
    return chain, released, read_calls(calls)[1]


def test_decimation_catches_up_without_skips_and_stays_plausible(tmp_path, segment):
    header, records = segment
    # Live, the loop was 0.75-1.9 s behind; scaled to 0.9 s at most, it is behind by 0.35-0.9 s throughout.
    records = _less_behind(records)
    chain, released, calls = _chain_run(tmp_path / "new", header, records, decimate_after_s=0.1, max_estimate_age_s=1.0)
    assert chain.restarts == 0 and chain.errors == [] and chain.catch_up_restarts == 0
    assert chain.not_estimated_by_reason == {"decimated": chain.not_estimated, "dropped": 0}
    assert chain.not_estimated > 20  # it was behind: captures were left out
    assert not any(c[0] in ("skip", "restart") for c in calls)  # the smoother never re-started a node
    estimates = [r.estimate for r in released if r.estimate is not None]
    assert len(estimates) > 20 and all(plausible(e.q) for e in estimates)
    # Half the captures at most are left out, never two in a row: the estimator sees a camera at half
    # its rate at worst (a capture the worker did not detect besides makes a 50 ms gap).
    estimated = {int(c[2].observations.frame[0]) for c in calls if c[0] == "push" and isinstance(c[2], CameraFrame)}
    from gaitsam.session import Session

    available = np.unique(Session.load(tmp_path / "new").markers.frame)
    left_out = ~np.isin(available, sorted(estimated))
    assert 0.3 < left_out.mean() <= 0.5 + 1e-9
    assert not np.any(left_out[1:] & left_out[:-1])


def test_a_capture_is_estimated_whole_or_left_out_whole(tmp_path, segment):
    header, records = segment
    records = _less_behind(records)
    _, _, calls = _chain_run(tmp_path / "whole", header, records, decimate_after_s=0.1, max_estimate_age_s=1.0)
    recorded = {}
    for c in calls:
        if c[0] == "push" and isinstance(c[2], CameraFrame):
            recorded.setdefault(int(c[2].observations.frame[0]), []).append(c[2].camera)
    from gaitsam.session import Session

    session = Session.load(tmp_path / "whole")
    cameras_per_capture = {}
    for f in session.markers.frames():
        cameras_per_capture.setdefault(int(f.observations.frame[0]), set()).add(f.camera)
    for capture, cameras in recorded.items():
        assert set(cameras) == cameras_per_capture[capture]


def test_a_loop_far_behind_restarts_the_estimator_once_and_starts_again_at_the_present(tmp_path, segment):
    header, records = segment
    records = _less_behind(records)
    # The loop falls 1.5 s further behind after a tenth of a second: for good, or for half a second, after
    # which it keeps pace (releasing each measurement 30 ms after its time).
    t0 = records[0][1]
    stall = [(r[0], r[1] + (1.5 if r[1] - t0 > 0.1 else 0.0), *r[2:]) for r in records]
    recovered = [
        (r[0], r[1] + 1.5 if 0.1 < r[1] - t0 < 0.6 else (r[1] if r[1] - t0 <= 0.1 else r[2].t + 0.03), *r[2:])
        for r in records
    ]
    chain, released, calls = _chain_run(tmp_path / "stall", header, stall, decimate_after_s=0.1, max_estimate_age_s=1.0)
    assert chain.catch_up_restarts == 1 and chain.restarts == 0
    kinds = [c[0] for c in calls]
    assert kinds.count("restart") == 1 and chain.not_estimated_by_reason["dropped"] > 40
    # Never caught up: not one frame pushed after the restart.
    assert not any(isinstance(c[2], CameraFrame) for c in calls[kinds.index("restart") + 1 :])
    chain, released, calls = _chain_run(
        tmp_path / "back", header, recovered, decimate_after_s=0.1, max_estimate_age_s=1.0
    )
    assert chain.catch_up_restarts == 1 and chain.restarts == 0 and chain.errors == []
    restart = [c[0] for c in calls].index("restart")
    after = [c for c in calls[restart:] if c[0] == "push" and isinstance(c[2], CameraFrame)]
    assert len(after) > 20 and all(c[2].t > records[0][2].t + 0.1 for c in after)
    estimates = [r.estimate for r in released if r.estimate is not None and r.estimate.t > after[0][2].t]
    assert len(estimates) > 5 and all(plausible(e.q) for e in estimates)
