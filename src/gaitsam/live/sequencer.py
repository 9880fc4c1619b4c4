"""Live measurements back in time order, for an estimator that takes them one at a time.

Live inputs do not arrive in time order: IMU samples come over LSL within a
millisecond of their timestamps, while a camera frame comes back from its detection
worker 5–20 ms after its capture, and two cameras' workers finish in either order.
The online estimators need the order :meth:`gaitsam.session.Session.measurement_stream`
gives a recorded session (by time; at equal times IMU samples first, in unit order,
then frames by camera name), so :class:`MeasurementSequencer` holds every measurement
until nothing earlier can still come, then releases it:

- an IMU stream can still deliver samples up to its next one: a measurement at time
  t waits until every IMU stream has reached t (or for ``imu_wait_s`` at most, after
  which a silent stream is passed over, counted in ``frames_before_imu``);
- a camera frame is announced by its worker when it is captured and delivered after
  detection: a measurement waits while an earlier frame is announced but not yet
  detected (for ``frame_wait_s`` at most), and until the clock is ``reorder_guard_s``
  past it, so that every camera's earlier capture has been announced.

A measurement that arrives after a later one was released is *late*: the estimator
never sees it (it cannot go back in time), but it is recorded and counted.  An IMU
sample that is not later than its stream's previous one (a duplicate or an
out-of-order timestamp) is counted and set aside.  Gaps longer than 1.5 nominal
periods in a stream's timestamps are counted as dropped samples.  Nothing is
dropped silently: :attr:`MeasurementSequencer.counts_` says where every measurement went.
"""

from __future__ import annotations

import heapq
import itertools
from collections import Counter
from dataclasses import dataclass, field

from gaitsam.session import CameraFrame, ImuSample

GAP_FACTOR = 1.5
"""An interval longer than this many nominal periods is a gap (as in ``gaitsam info``)."""

IMU_KIND = 0
FRAME_KIND = 1


@dataclass
class StreamCounts:
    """What happened to one stream's measurements.

    Attributes
    ----------
    received : int
        Measurements that arrived (for a camera: frames delivered by its worker).
    released : int
        Handed to the estimator, in time order.
    late : int
        Arrived after a later measurement was released: recorded, not estimated.
    rejected : int
        IMU samples not later than their stream's previous one (duplicated or out of
        order): set aside, not estimated.
    gaps, missing : int
        Gaps in the timestamps (longer than 1.5 nominal periods) and the samples or
        frames they lack, estimated from the nominal rate.
    empty : int
        Camera frames in which no bracelet marker was found (released, but nothing to
        estimate or record).
    skipped : int
        Camera frames the worker did not detect because it had fallen behind.
    announced : int
        Camera frames announced at capture.
    """

    received: int = 0
    released: int = 0
    late: int = 0
    rejected: int = 0
    gaps: int = 0
    missing: int = 0
    empty: int = 0
    skipped: int = 0
    announced: int = 0


@dataclass
class _Stream:
    rank: int
    period: float
    last_t: float | None = None
    counts: StreamCounts = field(default_factory=StreamCounts)

    def note_time(self, t: float) -> None:
        """Count a gap before ``t`` (times of one stream arrive in order)."""
        if self.last_t is not None and self.period > 0 and t - self.last_t > GAP_FACTOR * self.period:
            self.counts.gaps += 1
            self.counts.missing += max(1, round((t - self.last_t) / self.period) - 1)


class MeasurementSequencer:
    """Reorder live IMU samples and detected camera frames into the estimator's time order.

    Parameters
    ----------
    units : sequence of str
        IMU units, in the order ties are broken (:data:`gaitsam.conventions.UNIT_NAMES`).
    cameras : sequence of str
        Camera names.
    imu_rate_hz, camera_rate_hz : dict of str to float, optional
        Nominal rates, for counting gaps (default 100 Hz and 60 Hz).
    reorder_guard_s, imu_wait_s, frame_wait_s : float
        See :class:`gaitsam.live.config.TimingConfig`.

    Attributes
    ----------
    counts_ : dict of str to StreamCounts
        Per IMU unit (``imu_<unit>``) and per camera.
    events_ : Counter
        ``frames_before_imu`` (released while an IMU stream was silent) and
        ``frames_waited_out`` (a frame whose detection took longer than ``frame_wait_s``).
    """

    def __init__(
        self,
        units,
        cameras,
        *,
        imu_rate_hz: dict[str, float] | None = None,
        camera_rate_hz: dict[str, float] | None = None,
        reorder_guard_s: float = 0.005,
        imu_wait_s: float = 0.05,
        frame_wait_s: float = 0.25,
    ) -> None:
        imu_rate_hz = imu_rate_hz or {}
        camera_rate_hz = camera_rate_hz or {}
        self._imu = {u: _Stream(k, 1.0 / imu_rate_hz.get(u, 100.0)) for k, u in enumerate(units)}
        self._cameras = {c: _Stream(0, 1.0 / camera_rate_hz.get(c, 60.0)) for c in cameras}
        self.reorder_guard_s = float(reorder_guard_s)
        self.imu_wait_s = float(imu_wait_s)
        self.frame_wait_s = float(frame_wait_s)
        self._heap: list[tuple] = []
        self._seq = itertools.count()
        self._pending: dict[tuple[str, int], float] = {}  # announced, not yet delivered
        self._released_key: tuple | None = None
        self.counts_: dict[str, StreamCounts] = {f"imu_{u}": s.counts for u, s in self._imu.items()}
        self.counts_.update({c: s.counts for c, s in self._cameras.items()})
        self.events_: Counter = Counter()

    # ------------------------------------------------------------------ input
    def add_imu(self, sample: ImuSample) -> str:
        """Take one IMU sample; returns ``"ok"``, ``"late"`` or ``"rejected"``.

        ``ok`` and ``late`` samples belong in the unit's IMU file (they extend it in time
        order); a ``rejected`` one does not.
        """
        stream = self._imu[sample.unit]
        stream.counts.received += 1
        t = float(sample.t)
        if stream.last_t is not None and t <= stream.last_t:
            stream.counts.rejected += 1
            return "rejected"
        stream.note_time(t)
        stream.last_t = t
        key = (t, IMU_KIND, stream.rank)
        if self._released_key is not None and key < self._released_key:
            stream.counts.late += 1
            return "late"
        heapq.heappush(self._heap, (*key, next(self._seq), sample))
        return "ok"

    def announce_frame(self, camera: str, index: int, t: float) -> None:
        """A camera captured frame ``index`` at ``t``; its detection is on its way."""
        stream = self._cameras[camera]
        stream.counts.announced += 1
        self._pending[(camera, int(index))] = float(t)

    def skip_frame(self, camera: str, index: int) -> None:
        """The worker gave up on an announced frame (it had fallen behind)."""
        self._cameras[camera].counts.skipped += 1
        self._pending.pop((camera, int(index)), None)

    def add_frame(self, index: int, frame: CameraFrame) -> str:
        """Take one detected frame; returns ``"ok"`` or ``"late"``.

        ``ok`` frames are released in time order, those without any marker too (they
        still number a capture); a ``late`` frame's rows still belong in the session (see
        :class:`gaitsam.live.recorder.SessionRecorder`).
        """
        stream = self._cameras[frame.camera]
        stream.counts.received += 1
        self._pending.pop((frame.camera, int(index)), None)
        t = float(frame.t)
        if stream.last_t is None or t > stream.last_t:
            stream.note_time(t)
            stream.last_t = t
        if len(frame.observations) == 0:
            stream.counts.empty += 1
        key = (t, FRAME_KIND, frame.camera)
        if self._released_key is not None and key < self._released_key:
            stream.counts.late += 1
            return "late"
        heapq.heappush(self._heap, (t, FRAME_KIND, frame.camera, next(self._seq), frame))
        return "ok"

    # ------------------------------------------------------------------ output
    def release(self, now: float) -> list[ImuSample | CameraFrame]:
        """Every held measurement that nothing earlier can precede any more, in time order.

        ``now`` is the current time on the session clock (the LSL clock minus the
        session's origin).
        """
        out: list[ImuSample | CameraFrame] = []
        while self._heap:
            head = self._heap[0]
            t = head[0]
            if not self._can_release(t, head[1] == FRAME_KIND, now):
                break
            heapq.heappop(self._heap)
            self._released_key = head[:3]
            item = head[4]
            if head[1] == FRAME_KIND:
                self._cameras[item.camera].counts.released += 1
            else:
                self._imu[item.unit].counts.released += 1
            out.append(item)
        return out

    def flush(self) -> list[ImuSample | CameraFrame]:
        """Release everything still held (end of the session), in time order."""
        out = []
        while self._heap:
            head = heapq.heappop(self._heap)
            self._released_key = head[:3]
            item = head[4]
            counts = self._cameras[item.camera].counts if head[1] == FRAME_KIND else self._imu[item.unit].counts
            counts.released += 1
            out.append(item)
        self._pending.clear()
        return out

    def _can_release(self, t: float, is_frame: bool, now: float) -> bool:
        if now < t + self.reorder_guard_s:
            return False  # an earlier capture may not be announced yet
        for (camera, index), t_pending in list(self._pending.items()):
            if t_pending < t:
                if now - t_pending <= self.frame_wait_s:
                    return False
                # Its detection is overdue: stop holding later measurements for it.
                del self._pending[(camera, index)]
                self.events_["frames_waited_out"] += 1
        silent = False
        for stream in self._imu.values():
            if stream.last_t is None or stream.last_t < t:
                if now - t <= self.imu_wait_s:
                    return False
                silent = True
        if silent and is_frame:
            self.events_["frames_before_imu"] += 1
        return True

    @property
    def held(self) -> int:
        """Measurements waiting to be released."""
        return len(self._heap)

    def summary(self) -> dict:
        """Counts per stream and the events, as plain numbers (for ``live.json``)."""
        return {
            "streams": {name: vars(c).copy() for name, c in self.counts_.items()},
            "events": dict(self.events_),
        }
