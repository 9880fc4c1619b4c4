"""The progress reporter: plain lines in logs, one redrawn line on terminals, honest time left."""

from __future__ import annotations

import io

from gaitsam.progress import Progress, TrialProgress, format_duration, iterate, stage


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_plain_lines_in_a_log_are_throttled_and_carry_count_share_and_time_left():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress("pairs", total=10, stream=out, terminal=False, clock=clock)
    for k in range(10):
        clock.now += 1.0  # one item per second
        progress.advance(detail=f"pair {k}")
    progress.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    # The first line at once, then at most one per 2 s, the 10/10 line, and the closing line.
    assert lines[0] == "pairs: 1/10 (10 %), 1.0 s, about 9.0 s left: pair 0"
    assert "pairs: 3/10 (30 %), 3.0 s, about 7.0 s left: pair 2" in lines
    assert "pairs: 2/10" not in out.getvalue()
    assert lines[-2] == "pairs: 10/10 (100 %), 10 s: pair 9"
    assert lines[-1] == "pairs: 10/10 (100 %), 10 s: done"
    assert len(lines) == progress.lines == 7  # 1, 3, 5, 7, 9, 10, close


def test_terminal_redraws_one_line_and_ends_it():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress("frames", total=4, stream=out, terminal=True, interval_s=0.0, clock=clock)
    for _ in range(4):
        clock.now += 0.5
        progress.advance()
    progress.close()
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    assert text.count("\r") == 5
    assert text.rstrip().endswith("frames: 4/4 (100 %), 2.0 s: done")


def test_unknown_total_reports_count_and_elapsed_only():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress("LM iterations", stream=out, terminal=False, clock=clock)
    clock.now = 3.0
    progress.set(7, detail="error 1.2e+03")
    assert out.getvalue().splitlines()[-1] == "LM iterations: 7, 3.0 s: error 1.2e+03"
    assert progress.remaining_s is None


def test_write_keeps_messages_apart_from_the_progress_line():
    out = io.StringIO()
    progress = Progress("methods", total=2, stream=out, terminal=True, interval_s=0.0)
    progress.advance()
    progress.write("  batch: done")
    progress.close()
    visible = [part.split("\r")[-1] for part in out.getvalue().split("\n")]
    assert "  batch: done" in visible


def test_iterate_and_stage():
    out = io.StringIO()
    assert list(iterate([1, 2, 3], "items", stream=out, terminal=False)) == [1, 2, 3]
    assert out.getvalue().splitlines()[-1].startswith("items: 3/3 (100 %)")
    clock, out = FakeClock(), io.StringIO()
    with stage("writing the report", stream=out, clock=clock):
        clock.now = 65.0
    assert out.getvalue().splitlines() == ["writing the report ...", "writing the report: done in 1 min 05 s"]


def test_format_duration():
    assert format_duration(4.25) == "4.2 s"
    assert format_duration(42.4) == "42 s"
    assert format_duration(3725) == "1 h 02 min"


def test_a_disabled_reporter_counts_silently():
    out = io.StringIO()
    progress = Progress("LM iterations", total=5, stream=out, enabled=False)
    progress.set(3, detail="error 2.0")
    progress.write("message")
    progress.close()
    assert out.getvalue() == "" and progress.done == 3


def test_in_a_log_time_alone_is_written_every_30_s():
    """A long item with nothing new: one heartbeat line per 30 s, not one per refresh."""
    clock, out = FakeClock(), io.StringIO()
    progress = Progress("methods", total=4, stream=out, terminal=False, clock=clock)
    progress.set(0, detail="running batch")
    for _ in range(60):  # a minute of one-second refreshes
        clock.now += 1.0
        progress.refresh()
    lines = out.getvalue().splitlines()
    assert len(lines) == 3  # the first line, then at 30 s and 60 s
    assert lines[1] == "methods: 0/4 (0 %), 30 s: running batch"
    progress.detail = "running batch, isam2"  # a change is written as soon as the interval allows
    clock.now += 2.0
    progress.refresh()
    assert out.getvalue().splitlines()[-1].endswith("running batch, isam2")


def test_estimators_report_their_progress_when_asked_and_are_silent_otherwise(capsys):
    """The filters count the trial's seconds (as the online smoothers do offline), the batch its windows, into the
    stream the pipeline gives."""
    from pathlib import Path

    from gaitsam.estimators.registry import make_estimator
    from gaitsam.session import Session

    session = Session.load(Path(__file__).resolve().parents[1] / "data" / "sample" / "walk").input()
    make_estimator("ekf-fs").estimate(session)  # no stream: nothing written anywhere
    assert capsys.readouterr() == ("", "")
    for method, overrides, phrase in (
        ("ekf-fs", None, "ekf-fs: trial seconds filtered"),
        ("batch", {"batch.compute_covariance": False, "camera.refine": False}, "batch: windows solved: 1/1"),
    ):
        estimator = make_estimator(method, None, overrides)
        estimator.progress_stream = stream = io.StringIO()
        estimator.estimate(session)
        lines = stream.getvalue().splitlines()
        assert lines and all(line.startswith(method) for line in lines), lines
        assert any(phrase in line for line in lines) and lines[-1].endswith("done"), lines


def test_trial_progress_counts_whole_seconds_of_the_measurements_seen():
    from types import SimpleNamespace

    import numpy as np

    t = np.arange(10.0, 14.5, 0.01)
    session = SimpleNamespace(imu={"sacrum": SimpleNamespace(t=t)})
    session.markers = type("Markers", (), {"t": t[::2], "__len__": lambda self: t[::2].size})()
    out = io.StringIO()
    progress = TrialProgress.of_session("x: trial seconds", session, out)
    assert progress.total == 5  # 4.49 s of measurements: 5 seconds begun
    for ti in t:
        progress.at(ti)
    assert progress.done == 4
    progress.close()
    assert out.getvalue().splitlines()[-1].endswith("done")
    silent = TrialProgress.of_session("x", session, None)
    silent.at(13.0)
    assert not silent.enabled and silent.lines == 0
