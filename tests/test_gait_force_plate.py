"""Force-plate contacts and toe-offs against synthetic vertical forces with known events."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.gait.events import GaitEventError
from gaitsam.gait.force_plate import DEBOUNCE_S, force_plate_events

RATE = 1000.0


def _walk(noise_sd: float, seed: int = 0, toe_strike_n: float = 0.0):
    """Four stances of 0.7 s in 1.1 s strides: a light 40 ms heel touch, then loading to 700 N."""
    t = np.arange(0.0, 4.6, 1.0 / RATE)
    f = np.zeros_like(t)
    contacts = np.array([0.3003, 1.4007, 2.5001, 3.6004])
    toe_offs = contacts + 0.7
    for c, o in zip(contacts, toe_offs):
        s = (t >= c) & (t < o)
        u = (t[s] - c) / (o - c)
        # Heel touch: 100 N/s for 40 ms (4 N), then the double-hump stance force.
        touch = np.minimum(t[s] - c, 0.04) * 100.0
        load = np.clip((t[s] - c - 0.04) / 0.08, 0.0, 1.0) * 700.0 * (1.0 - 0.25 * np.sin(np.pi * u) ** 2)
        f[s] = touch + load * np.clip((o - t[s]) / 0.05, 0.0, 1.0)
    rng = np.random.default_rng(seed)
    f += rng.normal(0.0, noise_sd, t.size)
    if toe_strike_n:
        f[int(2.3 * RATE)] += toe_strike_n  # one-sample spike in swing
    return t, f, contacts, toe_offs


def test_onsets_follow_the_noise_floor_not_the_detection_threshold():
    t, f, contacts, toe_offs = _walk(noise_sd=0.5)
    events = force_plate_events(t, f)
    assert events.noise_sd_n == pytest.approx(0.5, rel=0.15)
    assert events.onset_threshold_n == pytest.approx(1.5, abs=0.3)
    # Onset 1.5 N is crossed 15 ms into the 100 N/s heel touch; a fixed 20 N rule would be 40+ ms late.
    np.testing.assert_allclose(events.contacts, contacts + 0.015, atol=0.006)
    assert np.all(events.detection_contacts - contacts > 0.04)
    # The offsets: the force falls from ~700 N to zero over the last 50 ms.
    np.testing.assert_allclose(events.toe_offs, toe_offs, atol=0.002)
    assert events.rejected == []


def test_a_noisy_plate_caps_the_onset_at_the_detection_threshold():
    t, f, contacts, _ = _walk(noise_sd=8.0, seed=1)
    events = force_plate_events(t, f)
    assert events.onset_threshold_n == pytest.approx(20.0)
    assert events.contacts.size == 4
    # White noise of 8 N at 1 kHz crosses 20 N a few times per second in swing: each such
    # spike is rejected and reported, none becomes a stride.
    assert len(events.rejected) > 0 and all("burst" in r.reason for r in events.rejected)
    # 20 N is crossed during the loading ramp, 41-42 ms after contact; a noise spike up to
    # DEBOUNCE_S before that crossing counts as its start.
    late = events.contacts - (contacts + 0.0414)
    assert np.all((late > -DEBOUNCE_S - 0.001) & (late < 0.005))


def test_a_spike_in_swing_is_rejected_and_reported():
    t, f, contacts, _ = _walk(noise_sd=0.5, toe_strike_n=80.0)
    events = force_plate_events(t, f)
    assert events.contacts.size == contacts.size
    assert len(events.rejected) == 1 and events.rejected[0].time == pytest.approx(2.3)


def test_stances_cut_by_the_recording_have_no_event_there():
    t, f, contacts, toe_offs = _walk(noise_sd=0.5)
    keep = (t > 0.5) & (t < 3.9)  # starts in the first stance, ends in the last
    events = force_plate_events(t[keep], f[keep])
    np.testing.assert_allclose(events.contacts, contacts[1:] + 0.015, atol=0.006)
    np.testing.assert_allclose(events.toe_offs, toe_offs[:3], atol=0.002)


@pytest.mark.parametrize(
    ("transform", "message"),
    [
        (lambda f: -f, "pass -force"),
        (lambda f: f / 1000.0, "expected newtons"),
        (lambda f: f + 100.0, "never unloaded"),
    ],
)
def test_bad_force_signals_are_refused_with_the_fix(transform, message):
    t, f, _, _ = _walk(noise_sd=0.5)
    with pytest.raises(GaitEventError, match=message):
        force_plate_events(t, transform(f), source="trial.csv: Fz")


def test_non_finite_force_names_the_sample():
    t, f, _, _ = _walk(noise_sd=0.5)
    f[1234] = np.nan
    with pytest.raises(GaitEventError, match=r"trial.csv: Fz.*sample 1234"):
        force_plate_events(t, f, source="trial.csv: Fz")
