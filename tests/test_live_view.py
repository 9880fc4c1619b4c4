"""The live view in a real headless Chromium: the skeleton and the angles, updated more than 10 times a second."""

from __future__ import annotations

import json
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX, opensim_to_clinical
from gaitsam.live.view import ANGLES, LiveView
from gaitsam.model import LowerLimbModel
from gaitsam.session import Session

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "walk"


@pytest.fixture
def view():
    """A live view fed the sample session's true coordinates at 60 Hz, as the live loop would."""
    session = Session.load(SAMPLE)
    view = LiveView(session.subject, history_s=5.0, rate_hz=20.0)
    view.serve("127.0.0.1", 0)
    stop = threading.Event()
    truth = session.truth

    def feed() -> None:
        start = time.monotonic()
        while not stop.is_set():
            t = time.monotonic() - start
            k = int(t * 60) % len(truth.t)
            view.update(t, truth.q[k])
            time.sleep(1 / 60)

    thread = threading.Thread(target=feed, daemon=True)
    thread.start()
    yield view, truth
    stop.set()
    thread.join(timeout=2)
    view.close()


def test_the_state_holds_the_skeleton_and_the_new_angles():
    session = Session.load(SAMPLE)
    truth = session.truth
    live_view = LiveView(session.subject, history_s=1.0)
    live_view.serve("127.0.0.1", 0)
    try:
        for k in range(180):  # 3 s at 60 Hz: only the last second is kept
            live_view.update(float(truth.t[k]), truth.q[k])
        with urllib.request.urlopen(live_view.url + "state", timeout=10) as reply:
            state = json.loads(reply.read())
    finally:
        live_view.close()
    assert state["layout"]["angles"] == [label for _, label in ANGLES]
    assert state["t"] == float(truth.t[179])
    times = np.array([t for t, _ in state["angles"]])
    assert times[0] >= truth.t[179] - 1.0 and times[-1] == truth.t[179] and np.all(np.diff(times) > 0)
    # Angles in clinical degrees (knee flexion positive), to the hundredth.
    k = np.searchsorted(truth.t, times)
    angles = np.array([a for _, a in state["angles"]])
    want = np.rad2deg(opensim_to_clinical(truth.q[k])[:, [COORDINATE_INDEX[name] for name, _ in ANGLES]])
    np.testing.assert_allclose(angles, want, atol=0.006)
    # The skeleton is the model's forward kinematics of the newest estimate, in R0.
    points = np.array(state["skeleton"])
    model = LowerLimbModel(session.subject)
    np.testing.assert_allclose(points[2], model.frame_pose(truth.q[179], "knee_centre_r")[:3, 3], atol=1e-4)
    hip, knee, ankle = points[1], points[2], points[3]
    assert hip[1] > knee[1] > ankle[1]  # R0: Y up


def test_the_page_in_headless_chromium_draws_more_than_ten_times_a_second(view, tmp_path):
    from webdriver import Chromium, chromium_or_skip

    binary, driver = chromium_or_skip()
    live_view, _ = view
    with Chromium(binary, driver) as browser:
        browser.get(live_view.url)
        deadline = time.monotonic() + 20
        while not (browser.execute("return window.gaitsamView && window.gaitsamView.draws") or 0):
            assert time.monotonic() < deadline, "the page drew nothing within 20 s"
            time.sleep(0.2)
        before = browser.execute("return Object.assign({}, window.gaitsamView, {now: performance.now()})")
        time.sleep(2.0)
        after = browser.execute("return Object.assign({}, window.gaitsamView, {now: performance.now()})")
        seconds = (after["now"] - before["now"]) / 1e3
        assert (after["events"] - before["events"]) / seconds >= 10.0
        assert (after["draws"] - before["draws"]) / seconds >= 10.0
        assert after["lastT"] > before["lastT"]
        assert after["angles"] - before["angles"] > 60  # the 60 Hz estimates, none dropped on the way
        # The skeleton canvas is drawn on (not blank) and the status line shows the angles.
        inked = browser.execute(
            """const c = document.getElementById('side'); const d = c.getContext('2d')
                 .getImageData(0, 0, c.width, c.height).data;
               let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n;"""
        )
        assert inked > 500
        status = browser.execute("return document.getElementById('status').textContent")
        assert "knee R" in status
        browser.screenshot(tmp_path / "live_view.png")
