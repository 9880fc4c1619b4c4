"""When the EKF steps: captures, camera frames or measurements; IMU times on the camera clock."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.estimators.ekf_schedule import ClockAlignment, StepSchedule
from gaitsam.session import CameraFrame, ImuSample, MarkerObservations

UNITS = ("sacrum", "heel_r", "heel_l")


def frame(t: float, camera: str, capture: int) -> CameraFrame:
    obs = MarkerObservations(
        t=np.array([t]),
        frame=np.array([capture]),
        camera=np.array([camera]),
        unit=np.array(["sacrum"]),
        role=np.array(["central"]),
        marker_id=np.array([0]),
        position=np.zeros((1, 3)),
        quaternion=np.array([[1.0, 0.0, 0.0, 0.0]]),
    )
    return CameraFrame(t=t, camera=camera, observations=obs)


def imu(t: float, unit: str) -> ImuSample:
    return ImuSample(t, unit, np.zeros(3), np.zeros(3))


def stream(duration: float = 0.1, drop: tuple[str, int] | None = None) -> list:
    """IMU at 100 Hz, cam0 at 60 Hz from 12 ms, cam1 4 ms after it, merged in time order."""
    items = [(t, 0, imu(t, u)) for t in np.arange(0.0, duration, 0.01) for u in UNITS]
    for k, t in enumerate(np.arange(0.012, duration, 1 / 60)):
        for cam, dt in (("cam0", 0.0), ("cam1", 0.004)):
            if drop != (cam, k):
                items.append((t + dt, 1, frame(t + dt, cam, k)))
    return [item for *_, item in sorted(items, key=lambda x: (x[0], x[1]))]


def steps_of(schedule: StepSchedule, items: list) -> list:
    return [s for item in items for s in schedule.push(item)] + schedule.finish()


def test_capture_stepping_fuses_both_cameras_with_the_latest_imu_samples() -> None:
    steps = steps_of(StepSchedule("capture", ("cam0", "cam1")), stream())
    assert len(steps) == 6  # captures at 12, 28.7, 45.3, 62, 78.7, 95.3 ms
    for k, step in enumerate(steps):
        t0 = 0.012 + k / 60
        assert [f.camera for f in step.frames] == ["cam0", "cam1"]
        assert step.t == pytest.approx(t0 + 0.002)  # the mean of the two frames' times
        # One sample per unit: the latest up to the capture's last frame.
        assert sorted(s.unit for s in step.imu) == sorted(UNITS)
        latest = np.floor((t0 + 0.004) / 0.01 + 1e-9) * 0.01
        assert all(s.t == pytest.approx(latest) for s in step.imu)
    # Each sample is used at most once (100 Hz IMU, 60 Hz captures: some are never used).
    used = [(s.unit, round(s.t, 6)) for step in steps for s in step.imu]
    assert len(used) == len(set(used))


def test_a_capture_missing_a_camera_steps_when_the_next_capture_begins() -> None:
    schedule = StepSchedule("capture", ("cam0", "cam1"))
    items = stream(drop=("cam1", 2))
    steps, when = [], []
    for i, item in enumerate(items):
        for s in schedule.push(item):
            steps.append(s)
            when.append(i)
    assert [len(s.frames) for s in steps] == [2, 2, 1, 2, 2, 2]
    assert items[when[2]].camera == "cam0" and items[when[2]].observations.frame[0] == 3
    assert steps[2].t == pytest.approx(0.012 + 2 / 60)
    assert schedule.finish() == []
    # The last capture without its second frame waits for the end of the stream.
    schedule = StepSchedule("capture", ("cam0", "cam1"))
    assert len([s for item in stream(drop=("cam1", 5)) for s in schedule.push(item)]) == 5
    assert [len(s.frames) for s in schedule.finish()] == [1]


def test_camera_and_event_stepping() -> None:
    items = stream()
    camera = steps_of(StepSchedule("camera", ("cam0", "cam1")), items)
    assert len(camera) == 12 and all(len(s.frames) == 1 for s in camera)
    # The second camera of a capture gets only the samples that came after the first one's step.
    assert sum(len(s.imu) for s in camera) == len({(s.unit, round(s.t, 6)) for st in camera for s in st.imu})
    event = steps_of(StepSchedule("event"), items)
    assert len(event) == len(items)


def test_clock_alignment_orders_shifted_imu_times_as_a_sort_would() -> None:
    for offset in (0.015, -0.007):
        items = stream(0.2)
        align = ClockAlignment(offset)
        out = [x for item in items for x in align.push(item)] + align.finish()

        def key(x):
            return (x.t, 1 if hasattr(x, "observations") else 0)

        expected = sorted(
            (ImuSample(x.t + offset, x.unit, x.acc, x.gyro) if not hasattr(x, "observations") else x for x in items),
            key=key,
        )
        assert [key(x) for x in out] == [key(x) for x in expected]
        assert [getattr(x, "unit", getattr(x, "camera", None)) for x in out] == [
            getattr(x, "unit", getattr(x, "camera", None)) for x in expected
        ]
    with pytest.raises(ValueError, match="time order"):
        align = ClockAlignment(0.01)
        align.push(imu(0.02, "sacrum"))
        align.push(imu(0.01, "sacrum"))
