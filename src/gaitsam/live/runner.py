"""``gaitsam live``: the live loop, from the IMU streams and the cameras to published joint angles.

One process runs the loop; each camera has its detection worker
(:mod:`gaitsam.live.capture`), and one thread per IMU stream waits on its LSL inlet.
Everything they deliver goes through one event queue to the loop, which

1. appends the raw measurements to the session folder (:class:`SessionRecorder`),
2. puts them back in time order (:class:`MeasurementSequencer`),
3. feeds them to the online estimator (:class:`LiveEstimator`),
4. publishes each estimate on LSL (:class:`EstimateOutlet`) and to the browser view,
5. prints the hip and knee angles about once a second.

The latency of an estimate is measured from its frame's capture time to the moment
it is pushed to the outlet, both on the LSL clock, and split into its stages (frame
delivery, decoding, detection, waiting for order, waiting behind the
estimator's earlier pushes of the batch, estimation).  The run's counts and
timings go to ``live.json`` in the session folder.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import multiprocessing as mp
import os
import queue as queue_module
import signal
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from gaitsam import __version__
from gaitsam.live.config import LabConfig, load_cameras, session_header
from gaitsam.pipeline import latency_statistics
from gaitsam.session import CameraFrame, ImuSample

SHOWN = (
    ("hip_flexion_r", "hip flex R"),
    ("knee_angle_r", "knee flex R"),
    ("hip_flexion_l", "hip flex L"),
    ("knee_angle_l", "knee flex L"),
)
"""What is printed once a second, in clinical signs (knee flexion positive)."""
LIVE_JSON_INTERVAL_S = 5.0
SOURCES_ENDED_SILENCE_S = 1.0
"""Once every camera source has ended, IMU streams silent this long (s) end the session."""


class LiveError(RuntimeError):
    """The live session cannot start or go on (a stream or camera is missing, a worker failed)."""


@dataclass
class LatencyLog:
    """Per published estimate: the capture-to-publish latency and its stages (s)."""

    total: list[float] = field(default_factory=list)
    stages: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    t: list[float] = field(default_factory=list)

    def add(self, t: float, total: float, stages: dict[str, float]) -> None:
        self.t.append(t)
        self.total.append(total)
        for name, value in stages.items():
            self.stages[name].append(value)

    def summary(self, block_s: float = 30.0) -> dict:
        """Percentiles overall, per stage, and per ``block_s`` of session time (does it grow?)."""
        t = np.asarray(self.t)
        total = np.asarray(self.total)
        blocks = {}
        if t.size:
            edges = np.arange(t.min(), t.max() + block_s, block_s)
            for a, b in itertools.pairwise(edges):
                blocks[f"{a - t.min():.0f}-{b - t.min():.0f} s"] = latency_statistics(total[(t >= a) & (t < b)])
        return {
            "capture_to_publish": latency_statistics(self.total),
            "stages": {name: latency_statistics(v) for name, v in self.stages.items()},
            "per_block": blocks,
        }


class LiveRun:
    """One live session (module docstring).

    Parameters
    ----------
    lab : LabConfig
    duration_s : float, optional
        Stop after this many seconds of session time (default: until Ctrl-C or until
        every source has ended).
    out : text stream
        Where the angles and messages are printed.
    quiet : bool
        Print only the start, warnings and the final summary.
    record_calls : path, optional
        Write every call made on the estimator to this new file (:mod:`gaitsam.live.calls`),
        to replay them offline.

    Attributes (after :meth:`run`)
    -------------------------------
    summary_ : dict
        What ``live.json`` holds.
    trajectory_ : Trajectory
        The estimator's trajectory (``finish()``).
    """

    def __init__(
        self,
        lab: LabConfig,
        *,
        duration_s: float | None = None,
        out=None,
        quiet: bool = False,
        record_calls: str | os.PathLike | None = None,
    ) -> None:
        self.lab = lab
        self.record_calls = record_calls
        self.duration_s = duration_s
        self.out = out or sys.stdout
        self.quiet = quiet
        self._stop = threading.Event()
        self.stop_reason = ""

    def say(self, message: str, *, always: bool = False) -> None:
        if always or not self.quiet:
            print(message, file=self.out, flush=True)

    def request_stop(self, reason: str) -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
            self._stop.set()

    # ------------------------------------------------------------------ setup
    def run(self) -> dict:
        """Run until stopped; returns the summary (also written to ``live.json``)."""
        from gaitsam.live import lsl
        from gaitsam.live.estimation import LiveEstimator
        from gaitsam.live.recorder import SessionRecorder
        from gaitsam.live.sequencer import MeasurementSequencer
        from gaitsam.vision.detect import BraceletMap

        lab = self.lab
        lsl.configure(lab.lsl_api_config)
        cameras = load_cameras(lab)
        header = session_header(lab, cameras)
        if not header.imu:
            raise LiveError(f"{lab.path}: no IMU stream of a unit the subject knows")
        # Built now to refuse a bad method config before anything starts; rebuilt from the
        # header as the recorded files give it back once the recorder has written them.
        LiveEstimator(lab.method, lab.method_config, lab.method_overrides, header)
        bracelets = BraceletMap.from_subject(header.subject, dictionary=lab.detection.dictionary)
        if lab.session_folder.exists():
            raise LiveError(f"{lab.session_folder} exists; a live session is written into a new folder")

        self.say(f"gaitsam live: {lab.method}; waiting for {len(lab.imu)} IMU stream(s) and {len(cameras)} camera(s)")
        inlets = {
            u: lsl.ImuInlet(lab.imu[u], timeout=lab.resolve_timeout_s, clock_sync=lab.clock_sync) for u in header.imu
        }
        lsl_t0 = lsl.local_clock()
        events: queue_module.Queue = queue_module.Queue()
        workers = _CameraWorkers(lab, cameras, bracelets, lsl_t0, events)
        threads: list[threading.Thread] = []
        recorder = None
        # The outlets go up before the cameras start, so that the lab's recorder is subscribed
        # by the first estimate.  Estimates follow the frames of free-running cameras: irregular.
        outlets = (
            lsl.EstimateOutlet(f"{lab.outlet_name}_coordinates", lab.method, 0.0, smoothed=False),
            lsl.EstimateOutlet(f"{lab.outlet_name}_coordinates_smoothed", lab.method, 0.0, smoothed=True),
        )
        try:
            workers.start()
            workers.wait_ready(lab.resolve_timeout_s + 30.0, self._stop)
            for unit, inlet in inlets.items():
                thread = threading.Thread(target=_pull_imu, args=(unit, inlet, events, self._stop), daemon=True)
                thread.start()
                threads.append(thread)
            created = _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat()
            self._metadata = {
                "created": created,
                "gaitsam_version": __version__,
                "recorded_live": True,
                "live_state": "recording",
                "lsl_t0": lsl_t0,
                "method": lab.method,
                "lab_config": str(lab.path.resolve()),
                "imu_sources": {u: inlet.source_id for u, inlet in inlets.items()},
                "camera_sources": {n: str(c.source) for n, c in lab.cameras.items()},
            }
            recorder = SessionRecorder(
                lab.session_folder,
                header,
                flush_interval_s=lab.timing.flush_interval_s,
                fsync_interval_s=lab.timing.fsync_interval_s,
            )
            estimator_header = recorder.header_as_recorded()
            estimator = LiveEstimator(lab.method, lab.method_config, lab.method_overrides, estimator_header)
            if self.record_calls is not None:
                from gaitsam.live.calls import CallRecorder, RecordingEstimator

                calls = CallRecorder(
                    self.record_calls,
                    {
                        "method": lab.method,
                        "config": lab.method_config,
                        "overrides": lab.method_overrides,
                        "filtered_std": True,
                        "session": estimator_header,
                    },
                    clock=lambda: lsl.local_clock() - lsl_t0,
                )
                estimator = RecordingEstimator(estimator, calls)
            sequencer = MeasurementSequencer(
                list(header.imu),
                list(cameras),
                imu_rate_hz={u: inlet.nominal_rate or 100.0 for u, inlet in inlets.items()},
                camera_rate_hz={n: workers.fps.get(n) or 60.0 for n in cameras},
                reorder_guard_s=lab.timing.reorder_guard_s,
                imu_wait_s=lab.timing.imu_wait_s,
                frame_wait_s=lab.timing.frame_wait_s,
            )
            view = self._start_view(header.subject)
            self.say(f"recording to {lab.session_folder}; publishing {lab.outlet_name}_coordinates (Ctrl-C stops)")
            loop = _Loop(self, lsl_t0, events, workers, recorder, sequencer, estimator, outlets, view)
            self._install_signal_handlers()
            loop.run()
            summary = loop.finish()
        finally:
            self._stop.set()
            workers.stop()
            for thread in threads:
                thread.join(timeout=1.0)
            for inlet in inlets.values():
                inlet.close()
            if recorder is not None and not recorder.closed:
                # An error stopped the loop: keep what was recorded.
                recorder.close({**getattr(self, "_metadata", {}), "live_state": "failed"}, {"stopped": "error"})
        self.summary_ = summary
        return summary

    def _start_view(self, subject):
        d = self.lab.display
        if not d.view:
            return None
        from gaitsam.live.view import LiveView

        view = LiveView(subject, history_s=d.view_history_s, rate_hz=d.view_rate_hz)
        try:
            view.serve(d.view_address, d.view_port)
        except OSError as e:  # the port is taken: the session matters more than its view
            self.say(
                f"warning: no live view ({d.view_address}:{d.view_port}: {e}); set [display] view_port", always=True
            )
            return None
        self.say(f"live view: {view.url}")
        return view

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def handler(signum, _frame):
            self.request_stop("Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name)

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


# ============================================================================ inputs
def _pull_imu(unit, inlet, events, stop) -> None:
    """One IMU stream's thread: chunks of samples onto the event queue, until stopped."""
    from gaitsam.live.lsl import lost_error

    try:
        while not stop.is_set():
            stamps, values = inlet.pull(timeout=0.1)
            if stamps.size:
                events.put(("imu", unit, stamps, values))
    except lost_error():
        events.put(("imu_lost", unit))
    except Exception as e:  # the loop must hear of it
        events.put(("imu_error", unit, f"{type(e).__name__}: {e}"))


class _CameraWorkers:
    """The detection workers of every camera, and the thread that forwards their messages."""

    def __init__(self, lab: LabConfig, cameras: dict, bracelets, lsl_t0: float, events) -> None:
        from gaitsam.live.capture import CameraWorkerSpec

        self.lab = lab
        self.events = events
        self.specs = [
            CameraWorkerSpec(
                config=lab.cameras[name],
                camera=camera,
                bracelets=bracelets,
                detection=lab.detection,
                lsl_t0=lsl_t0,
                max_frame_age_s=lab.timing.max_frame_age_s,
                resolve_timeout_s=lab.resolve_timeout_s,
                clock_sync=lab.clock_sync,
                opencv_threads=1 if lab.detection.processes else None,
            )
            for name, camera in cameras.items()
        ]
        self.fps: dict[str, float | None] = {}
        self.ended: dict[str, dict] = {}
        self._workers: list = []
        self._forwarder = None
        self._ready: set[str] = set()
        self._early: list = []

    def start(self) -> None:
        from gaitsam.live.capture import camera_worker

        if self.lab.detection.processes:
            context = mp.get_context("spawn")
            self.queue = context.Queue()
            self.stop_event = context.Event()
            for spec in self.specs:
                process = context.Process(
                    target=camera_worker,
                    args=(spec, self.queue, self.stop_event),
                    kwargs={"nice": self.lab.detection.nice},
                    name=f"gaitsam-camera-{spec.config.name}",
                )
                process.daemon = True
                process.start()
                self._workers.append(process)
            self._forward_stop = threading.Event()
            self._forwarder = threading.Thread(target=self._forward, daemon=True)
            self._forwarder.start()
        else:
            self.queue = self.events
            self.stop_event = threading.Event()
            for spec in self.specs:
                thread = threading.Thread(target=camera_worker, args=(spec, self.events, self.stop_event), daemon=True)
                thread.start()
                self._workers.append(thread)

    def _forward(self) -> None:
        """Move the workers' messages to the event queue; once told to stop, until their queue is empty."""
        while True:
            try:
                message = self.queue.get(timeout=0.1)
            except queue_module.Empty:
                if self._forward_stop.is_set():
                    return
                continue
            except (EOFError, OSError):
                return
            self.events.put(message)

    def wait_ready(self, timeout: float, stop) -> None:
        """Until every worker has opened its source (its first frame); errors are raised."""
        deadline = time.monotonic() + timeout
        while len(self._ready) < len(self.specs):
            if stop.is_set():
                raise LiveError("stopped before every camera was ready")
            if time.monotonic() > deadline:
                missing = sorted({s.config.name for s in self.specs} - self._ready)
                raise LiveError(f"camera(s) {missing} delivered no frame within {timeout:.0f} s")
            try:
                message = self.events.get(timeout=0.1)
            except queue_module.Empty:
                continue
            if message[0] == "ready":
                self._ready.add(message[1])
                self.fps[message[1]] = message[2].get("fps")
            elif message[0] == "error":
                raise LiveError(f"camera {message[1]}: {message[2]}")
            else:
                self._early.append(message)
        for message in self._early:
            self.events.put(message)

    @property
    def all_ended(self) -> bool:
        return len(self.ended) == len(self.specs)

    def stop(self) -> None:
        self.stop_event.set()
        for worker in self._workers:
            worker.join(timeout=3.0)
            if hasattr(worker, "terminate") and worker.is_alive():
                worker.terminate()
                worker.join(timeout=1.0)
        if self._forwarder is not None:
            # Forward what the workers sent before they stopped, then stop forwarding.
            self._forward_stop.set()
            self._forwarder.join(timeout=10.0)


# ============================================================================ the chain
PLAUSIBLE_ANGLE_RAD = np.pi
PLAUSIBLE_TRANSLATION_M = 10.0


def plausible(q: np.ndarray) -> bool:
    """False for an estimate no walking person has: non-finite, a joint beyond 180°, the pelvis 10 m away."""
    from gaitsam.conventions import ROTATION_INDICES, TRANSLATION_INDICES

    q = np.asarray(q)
    return bool(
        np.isfinite(q).all()
        and np.all(np.abs(q[ROTATION_INDICES]) <= PLAUSIBLE_ANGLE_RAD)
        and np.all(np.abs(q[TRANSLATION_INDICES]) <= PLAUSIBLE_TRANSLATION_M)
    )


@dataclass
class Released:
    """What one released measurement gave: its filtered estimate, smoothed ones that fell due, push time.

    ``frame`` is the camera frame pushed, or None when an IMU sample completed an estimate
    (the EKF steps once per capture, when the capture is complete: that can be at the
    next IMU sample).  An estimate's ``t`` is the capture time it estimates.
    """

    frame: CameraFrame | None
    estimate: object | None
    smoothed: list
    push_s: float
    queued_s: float = 0.0
    """From the sequencer's release to the start of this push: the pushes (and publications) before it."""


class LiveChain:
    """What the live loop does with each measurement, without any I/O of its own.

    IMU samples and detected frames go to the recorder (raw, as they arrive) and to the
    sequencer; what the sequencer releases, in time order, goes to the recorder's
    marker file and to the estimator.  An estimator that fails is restarted at the next
    frame (from that frame's unit poses, as at the start), and so is one whose estimate
    is implausible (:func:`plausible`, a diverged filter): the recording goes on.

    A loop that is behind (a capture released more than ``decimate_after_s`` after it
    was taken) estimates every other capture: a capture is left out when the one before
    it was estimated, so the estimator sees a camera at half its rate, with no gap long
    enough to open an IMU-only node, and needs half the CPU.  A loop more than
    ``max_estimate_age_s`` behind restarts the estimator and leaves every capture out
    until one is released within half of it, where the new stream starts (and goes on
    decimated until the loop is back within ``decimate_after_s``).
    (Telling the smoother which frames it skips, :meth:`LiveEstimator.skip`, made it
    re-start the node after each gap from one frame's unit poses, between IMU-only
    nodes: it diverged within seconds, the restarts of issue 17.)
    The decision is taken once per capture, at its first frame, and its other cameras'
    frames follow it: a capture half estimated would let the smoother merge one
    camera's frame with the other camera's next one (10 ms apart) into one node.

    Parameters
    ----------
    recorder : SessionRecorder
    sequencer : MeasurementSequencer
    estimator : LiveEstimator
    decimate_after_s, max_estimate_age_s : float
        See :class:`gaitsam.live.config.TimingConfig`.
    capture_period_s : float
        The cameras' frame period: a capture is left out only when the last one
        estimated is at most 1.5 periods before it.
    """

    def __init__(
        self,
        recorder,
        sequencer,
        estimator,
        *,
        decimate_after_s: float = np.inf,
        max_estimate_age_s: float = np.inf,
        capture_period_s: float = 1.0 / 60.0,
    ) -> None:
        self.recorder = recorder
        self.sequencer = sequencer
        self.estimator = estimator
        self.decimate_after_s = float(decimate_after_s)
        self.max_estimate_age_s = float(max_estimate_age_s)
        self.capture_period_s = float(capture_period_s)
        self.errors: list[str] = []
        self.restarts = 0
        self.not_estimated = 0
        self.not_estimated_by_reason = {"decimated": 0, "dropped": 0}
        self.catch_up_restarts = 0
        self._catching_up = False
        self._capture: tuple[int, str] | None = None  # (capture index, decision) of the newest capture
        self._last_estimated_t = -np.inf
        self.frame_push_cpu_s = 0.0  # CPU of the estimator's frame pushes and IMU pushes (this thread)
        self.imu_push_cpu_s = 0.0

    def imu(self, sample: ImuSample) -> str:
        status = self.sequencer.add_imu(sample)
        self.recorder.add_imu(sample.unit, sample.t, sample.acc, sample.gyro, rejected=status == "rejected")
        return status

    def captured(self, camera: str, index: int, t: float) -> None:
        self.sequencer.announce_frame(camera, index, t)

    def skipped(self, camera: str, index: int) -> None:
        self.sequencer.skip_frame(camera, index)

    def frame(self, index: int, frame: CameraFrame) -> str:
        status = self.sequencer.add_frame(index, frame)
        if status == "late":
            self.recorder.add_frame(frame, late=True)
        return status

    def release(self, now: float) -> Iterator[Released]:
        """Process what the sequencer releases at ``now``; the frames' results, in time order.

        A generator: each result is yielded as soon as its push returns, so that it can be
        published before the next measurement of the batch is pushed (a batch of a loop
        that was busy holds many; its first estimate need not wait for its last).
        """
        released = time.perf_counter()
        for m in self.sequencer.release(now):
            result = self._process(m, now, released)
            if result is not None:
                yield result

    def flush(self, now: float | None = None) -> Iterator[Released]:
        """Process everything still held (end of the session); ``now`` as in :meth:`release` (None: all estimated)."""
        released = time.perf_counter()
        for m in self.sequencer.flush():
            result = self._process(m, now, released)
            if result is not None:
                yield result

    def _process(self, item, now: float | None, released: float) -> Released | None:
        if not isinstance(item, CameraFrame):
            start = time.perf_counter()
            cpu = time.thread_time()  # the loop's thread alone: not the IMU inlets' nor the forwarder's
            estimate = self._push(item)
            self.imu_push_cpu_s += time.thread_time() - cpu
            if estimate is None:
                return None
            return Released(
                None, estimate, self.estimator.pop_smoothed(), time.perf_counter() - start, start - released
            )
        item = self.recorder.add_frame(item)
        if not len(item.observations):
            return None  # no marker seen: it numbers a capture, and gives the estimator nothing
        decision = self._decide(int(item.observations.frame[0]), item.t, now)
        if decision != "estimate":
            # The estimator is behind: this frame is recorded, not estimated, so that the
            # estimates catch up with the present instead of falling further behind.
            self.not_estimated += 1
            self.not_estimated_by_reason[decision] += 1
            return None
        self._last_estimated_t = item.t
        start = time.perf_counter()
        cpu = time.thread_time()
        estimate = self._push(item)
        push_s = time.perf_counter() - start
        self.frame_push_cpu_s += time.thread_time() - cpu
        return Released(item, estimate, self.estimator.pop_smoothed(), push_s, start - released)

    def _decide(self, capture: int, t: float, now: float | None) -> str:
        """``estimate``, ``decimated`` or ``dropped``: what becomes of capture ``capture`` (class docstring)."""
        if self._capture is not None and self._capture[0] == capture:
            return self._capture[1]  # the capture's first frame decided
        age = 0.0 if now is None else now - t
        if self._catching_up and age > 0.5 * self.max_estimate_age_s:
            decision = "dropped"
        elif age > self.max_estimate_age_s:
            # Far behind: a new stream, cheap to feed IMU samples to until the loop has caught up.
            decision = "dropped"
            self._catching_up = True
            self.catch_up_restarts += 1
            self.estimator.restart()
        elif age > self.decimate_after_s and t - self._last_estimated_t <= 1.5 * self.capture_period_s:
            decision = "decimated"
        else:
            decision = "estimate"
            self._catching_up = False
        self._capture = (capture, decision)
        return decision

    def _push(self, item):
        try:
            estimate = self.estimator.push(item)
        except Exception as e:
            self.errors.append(f"t = {item.t:.3f} s: estimator failed ({type(e).__name__}: {str(e).strip()[:300]})")
            self.estimator.restart()
            self.restarts += 1
            return None
        if estimate is not None and not plausible(estimate.q):
            # A diverged estimate is not published: the estimator starts again at the next frame.
            self.errors.append(
                f"t = {item.t:.3f} s: implausible estimate (a joint beyond 180° or the pelvis 10 m away)"
            )
            self.estimator.restart()
            self.restarts += 1
            return None
        return estimate


# ============================================================================ the loop
class _Loop:
    """The body of :meth:`LiveRun.run`, with its state."""

    def __init__(self, run: LiveRun, lsl_t0, events, workers, recorder, sequencer, estimator, outlets, view) -> None:
        from gaitsam.live import lsl

        self.run_ = run
        self.lsl = lsl
        self.lsl_t0 = lsl_t0
        self.events = events
        self.workers = workers
        self.recorder = recorder
        self.sequencer = sequencer
        timing = run.lab.timing
        self.chain = LiveChain(
            recorder,
            sequencer,
            estimator,
            decimate_after_s=timing.decimate_after_s,
            max_estimate_age_s=timing.max_estimate_age_s,
            capture_period_s=1.0 / max([f or 60.0 for f in workers.fps.values()] or [60.0]),
        )
        self.outlets = outlets
        self.view = view
        self.latency = LatencyLog()
        self.push_s: list[float] = []
        self.frame_timing: dict[tuple[str, float], dict] = {}
        self.n_filtered = 0
        self.n_smoothed = 0
        self.imu_lost: set[str] = set()
        self.errors = self.chain.errors
        self.next_print: float | None = None
        self.last_estimate = None
        self.wall0 = time.perf_counter()
        self.cpu0 = time.process_time()
        self.thread_cpu0 = time.thread_time()
        self.load_start = os.getloadavg()
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.last_imu_wall = time.monotonic()
        self.reported_restarts = 0

    def now(self) -> float:
        return self.lsl.local_clock() - self.lsl_t0

    def run(self) -> None:
        run = self.run_
        last_json = time.monotonic()
        while not run._stop.is_set():
            timeout = 0.002 if self.sequencer.held else 0.05
            try:
                self.handle(self.events.get(timeout=timeout))
                while True:
                    self.handle(self.events.get_nowait())
            except queue_module.Empty:
                pass
            self.publish_all(self.chain.release(self.now()))
            self.recorder.tick(time.monotonic(), run._metadata)
            if time.monotonic() - last_json > LIVE_JSON_INTERVAL_S and self.recorder.session_written:
                self.recorder.write_live_json(self.summary(final=False))
                last_json = time.monotonic()
            if run.duration_s is not None and self.last_t is not None and self.first_t is not None:
                if self.last_t - self.first_t >= run.duration_s:
                    run.request_stop(f"duration {run.duration_s:g} s reached")
            imu_silent = time.monotonic() - self.last_imu_wall > SOURCES_ENDED_SILENCE_S
            if self.workers.all_ended and (imu_silent or len(self.imu_lost) == len(self.recorder.header.imu)):
                run.request_stop("every source ended")

    def handle(self, message) -> None:
        kind = message[0]
        if kind == "imu":
            _, unit, stamps, values = message
            for t_lsl, row in zip(stamps.tolist(), values, strict=True):
                self.chain.imu(ImuSample(t=t_lsl - self.lsl_t0, unit=unit, acc=row[:3], gyro=row[3:]))
            if self.first_t is None:
                self.first_t = float(stamps[0] - self.lsl_t0)
            self.last_t = float(stamps[-1] - self.lsl_t0)
            self.last_imu_wall = time.monotonic()
        elif kind == "captured":
            _, camera, index, t = message
            self.chain.captured(camera, index, t)
        elif kind == "frame":
            _, camera, index, t, observations, timing = message
            timing["received"] = self.lsl.local_clock() - (self.lsl_t0 + t)
            if self.chain.frame(index, CameraFrame(t=t, camera=camera, observations=observations)) == "ok":
                self.frame_timing[(camera, t)] = timing
        elif kind == "skipped":
            _, camera, index, _t = message
            self.chain.skipped(camera, index)
        elif kind == "end":
            self.workers.ended[message[1]] = message[2]
        elif kind == "imu_lost":
            self.imu_lost.add(message[1])
            self.run_.say(f"warning: IMU stream of {message[1]} lost", always=True)
        elif kind == "imu_error":
            self.imu_lost.add(message[1])
            self.errors.append(f"IMU {message[1]}: {message[2]}")
            self.run_.say(f"error: IMU stream of {message[1]}: {message[2]}", always=True)
        elif kind == "error":
            self.errors.append(f"camera {message[1]}: {message[2]}")
            self.run_.say(f"error: camera {message[1]}: {message[2]}", always=True)
            self.workers.ended[message[1]] = {"error": message[2]}
        elif kind == "ready":
            pass

    def publish_all(self, released: list[Released]) -> None:
        for r in released:
            timing = {}
            if r.frame is not None:
                timing = self.frame_timing.pop((r.frame.camera, r.frame.t), {})
                self.push_s.append(r.push_s)
            if r.estimate is not None:
                self.publish(r.estimate, smoothed=False)
                published = self.lsl.local_clock() - (self.lsl_t0 + r.estimate.t)
                stages = {}
                if timing:  # the frame's own stages, when the estimate came with its frame
                    stages = dict(timing)
                    stages["released"] = published - r.push_s - r.queued_s
                    stages["queued"] = published - r.push_s
                    stages["published"] = published
                self.latency.add(r.estimate.t, published, _stage_durations(stages))
            for smoothed in r.smoothed:
                self.publish(smoothed, smoothed=True)
        if self.chain.restarts > self.reported_restarts:
            self.reported_restarts = self.chain.restarts
            self.run_.say(f"error: the estimator failed ({self.errors[-1]}); restarted", always=True)

    def publish(self, estimate, *, smoothed: bool) -> None:
        outlet = self.outlets[1 if smoothed else 0]
        outlet.push(estimate.q, estimate.q_std, self.lsl_t0 + estimate.t)
        if smoothed:
            self.n_smoothed += 1
            return
        self.n_filtered += 1
        self.last_estimate = estimate
        if self.view is not None:
            self.view.update(estimate.t, estimate.q)
        self.maybe_print(estimate)

    def maybe_print(self, estimate) -> None:
        from gaitsam.conventions import COORDINATE_INDEX, coordinates_to_display, opensim_to_clinical

        interval = self.run_.lab.display.print_interval_s
        if self.run_.quiet or interval <= 0:
            return
        if self.next_print is None:
            self.next_print = estimate.t
        if estimate.t < self.next_print:
            return
        self.next_print = estimate.t + interval
        shown = coordinates_to_display(opensim_to_clinical(estimate.q))
        parts = [f"{label} {shown[COORDINATE_INDEX[c]]:6.1f}°" for c, label in SHOWN]
        recent = latency_statistics(self.latency.total[-200:])
        latency = f"  | latency p95 {recent['p95_ms']:.0f} ms" if recent["n"] else ""
        self.run_.say(f"t = {estimate.t:7.2f} s  " + "  ".join(parts) + latency)

    # ------------------------------------------------------------------ end
    def drain(self) -> None:
        """Take what the workers sent before stopping, then release everything held."""
        try:
            while True:
                self.handle(self.events.get(timeout=0.2))
        except queue_module.Empty:
            pass
        self.publish_all(self.chain.flush(self.now()))  # what is too old by then is recorded, not estimated

    def summary(self, *, final: bool) -> dict:
        wall = time.perf_counter() - self.wall0
        span = (self.last_t - self.first_t) if self.first_t is not None and self.last_t is not None else 0.0
        return {
            "final": final,
            "stopped": self.run_.stop_reason,
            "method": self.run_.lab.method,
            "session_time_s": span,
            "wall_time_s": wall,
            "cpu_time_s": time.process_time() - self.cpu0,
            "cpu_s_by_part": {
                "estimator_frames": self.chain.frame_push_cpu_s,
                "estimator_imu_samples": self.chain.imu_push_cpu_s,
                "loop_thread": time.thread_time() - self.thread_cpu0,
                "whole_process": time.process_time() - self.cpu0,
            },
            "load_average_start": list(self.load_start),
            "load_average_now": list(os.getloadavg()),
            "estimates": {"filtered": self.n_filtered, "smoothed": self.n_smoothed},
            "latency": self.latency.summary(),
            "estimator_push": latency_statistics(self.push_s),
            "estimator_restarts": self.chain.restarts,
            "frames_not_estimated": self.chain.not_estimated,
            "frames_not_estimated_by_reason": dict(self.chain.not_estimated_by_reason),
            "estimator_catch_up_restarts": self.chain.catch_up_restarts,
            "sequencer": self.sequencer.summary(),
            "workers": dict(self.workers.ended),
            "rows_written": self.recorder.rows_written(),
            "late_frames_recorded": self.recorder.late_frames,
            "errors": self.errors,
        }

    def finish(self) -> dict:
        run = self.run_
        self.workers.stop()
        self.drain()
        try:
            run.trajectory_ = self.chain.estimator.finish()
        except ValueError as e:  # nothing was estimated
            run.trajectory_ = None
            self.errors.append(str(e))
        self.recorder.flush()  # so that the summary's row counts are the files'
        summary = self.summary(final=True)
        ended = run.stop_reason == "every source ended" or run.stop_reason.startswith("duration")
        state = "complete" if ended else "stopped"
        metadata = {**run._metadata, "live_state": state, "live_stopped": run.stop_reason}
        self.recorder.close(metadata, summary)
        if self.view is not None:
            self.view.close()
        return summary


def _stage_durations(stages: dict[str, float]) -> dict[str, float]:
    """Cumulative stage times since capture → the time spent in each stage."""
    order = ["arrival", "decoded", "detected", "received", "released", "queued", "published"]
    names = {
        "arrival": "frame_delivery",
        "decoded": "decode",
        "detected": "detect",
        "received": "to_loop",
        "released": "ordering",
        "queued": "behind_earlier_pushes",
        "published": "estimate_and_publish",
    }
    out = {}
    previous = 0.0
    for key in order:
        if key in stages:
            out[names[key]] = stages[key] - previous
            previous = stages[key]
    return out


def run_live(lab: LabConfig, **kwargs) -> LiveRun:
    """Run a live session from ``lab``; returns the finished :class:`LiveRun`."""
    run = LiveRun(lab, **kwargs)
    run.run()
    return run
