"""A record of every call the live loop makes on its estimator, and its replay offline.

The live loop decides, measurement by measurement, what its estimator gets: which
samples and frames are pushed, in which order and with which timestamps, which frames
are skipped to catch up, when the estimator is restarted.  An estimate that goes wrong
live and not offline comes from one of those decisions; :class:`CallRecorder` writes
them down (``gaitsam live --record-calls FILE``, a debugging aid), and
:func:`replay_calls` makes the same calls on a fresh estimator, deterministically, so
that the first bad push can be found and looked at without the live chain.

The file is a sequence of pickled records (this module writes and reads them; it is
a debugging file of this version of gaitsam, not an exchange format):

``("header", {...})``
    method, config, overrides, ``filtered_std`` and the header session the estimator was built from;
``("push", now, measurement, outcome)``
    an :class:`~gaitsam.session.ImuSample` or :class:`~gaitsam.session.CameraFrame` and what
    the estimator returned: None, ``("estimate", t, q)`` or ``("error", message)``;
``("skip", now, frame)``
    a frame recorded but not estimated (the loop was behind);
``("restart", now)``;
``("end",)``
    written when the run ends cleanly: a file without it was cut short.

``now`` is the session time at the call (the live clock), so that a replay can tell how
old each measurement was when it was pushed.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CALLS_FORMAT = "gaitsam-live-calls/1"


class CallRecorder:
    """Write the estimator calls of a live run to ``path`` (a new file: never overwritten).

    Parameters
    ----------
    path : path
    header : dict
        ``method``, ``config``, ``overrides``, ``filtered_std`` and ``session`` (the header
        the live estimator was built from).
    clock : callable
        The session time now (s).
    """

    def __init__(self, path: str | Path, header: dict, clock) -> None:
        self.path = Path(path)
        try:
            self._file = open(self.path, "xb")  # open until close()
        except FileExistsError:
            raise FileExistsError(f"{self.path} exists; --record-calls writes a new file") from None
        self.clock = clock
        self._write(("header", {"format": CALLS_FORMAT, **header}))

    def _write(self, record: tuple) -> None:
        pickle.dump(record, self._file, protocol=pickle.HIGHEST_PROTOCOL)

    def push(self, measurement, outcome) -> None:
        self._write(("push", self.clock(), measurement, outcome))

    def skip(self, frame) -> None:
        self._write(("skip", self.clock(), frame))

    def restart(self) -> None:
        self._write(("restart", self.clock()))

    def close(self) -> None:
        if not self._file.closed:
            self._write(("end",))
            self._file.close()


class RecordingEstimator:
    """A :class:`~gaitsam.live.estimation.LiveEstimator` whose calls go to a :class:`CallRecorder` too."""

    def __init__(self, estimator, recorder: CallRecorder) -> None:
        self.estimator = estimator
        self.calls = recorder

    def push(self, measurement):
        try:
            estimate = self.estimator.push(measurement)
        except Exception as e:
            self.calls.push(measurement, ("error", f"{type(e).__name__}: {e}"))
            raise
        outcome = None if estimate is None else ("estimate", float(estimate.t), np.array(estimate.q))
        self.calls.push(measurement, outcome)
        return estimate

    def skip(self, frame) -> None:
        self.calls.skip(frame)
        self.estimator.skip(frame)

    def restart(self) -> None:
        self.calls.restart()
        self.estimator.restart()

    def finish(self):
        self.calls.close()
        return self.estimator.finish()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.estimator, name)


def read_calls(path: str | Path) -> tuple[dict, list[tuple], bool]:
    """``(header, records, complete)`` of a calls file; ``complete`` is False for a file cut short."""
    path = Path(path)
    records = []
    complete = False
    with open(path, "rb") as f:
        try:
            kind, header = pickle.load(f)
        except (EOFError, pickle.UnpicklingError, ValueError) as e:
            raise ValueError(f"{path}: not a gaitsam live calls file ({e})") from None
        if kind != "header" or header.get("format") != CALLS_FORMAT:
            raise ValueError(f"{path}: not a {CALLS_FORMAT} file (first record {kind!r})")
        while True:
            try:
                record = pickle.load(f)
            except (EOFError, pickle.UnpicklingError):
                break  # a run killed while writing
            if record[0] == "end":
                complete = True
                break
            records.append(record)
    return header, records, complete


@dataclass
class ReplayedCalls:
    """What :func:`replay_calls` found.

    Attributes
    ----------
    pushes : int
    implausible, errors : list of (index, t, now)
        Replayed pushes whose estimate was implausible or raised: record index, measurement time, live time.
    live_restarts : list of (index, now)
        The restarts the live run made.
    max_difference_rad : float
        Largest difference between a replayed estimate and the live one (should be 0: same calls, same code).
    first_difference : int or None
        Record index of the first push whose estimate differs from the live one by more than 1e-9.
    """

    pushes: int = 0
    implausible: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    live_restarts: list = field(default_factory=list)
    max_difference_rad: float = 0.0
    first_difference: int | None = None


def make_estimator(header: dict):
    """A fresh :class:`~gaitsam.live.estimation.LiveEstimator` as the live run built it."""
    from gaitsam.live.estimation import LiveEstimator

    return LiveEstimator(
        header["method"],
        header["config"],
        header["overrides"],
        header["session"],
        filtered_std=header.get("filtered_std", True),
    )


def replay_calls(header: dict, records: list[tuple], *, stop: int | None = None) -> ReplayedCalls:
    """Make the recorded calls (``records[:stop]``) on a fresh estimator, as the live run made them.

    The recorded restarts are replayed where they happened, so that the replay stays on
    the live run's course even where it would decide otherwise; an implausible estimate
    or an error the replay meets is reported, not acted upon.
    """
    from gaitsam.live.runner import plausible

    estimator = make_estimator(header)
    out = ReplayedCalls()
    for index, record in enumerate(records[:stop]):
        kind = record[0]
        if kind == "push":
            _, now, measurement, outcome = record
            out.pushes += 1
            try:
                estimate = estimator.push(measurement)
            except Exception:
                out.errors.append((index, float(measurement.t), now))
                continue
            if estimate is None:
                continue
            if not plausible(estimate.q):
                out.implausible.append((index, float(measurement.t), now))
            if outcome is not None and outcome[0] == "estimate":
                difference = float(np.max(np.abs(estimate.q - outcome[2])))
                if not np.isfinite(difference):
                    difference = np.inf if np.isfinite(outcome[2]).all() != np.isfinite(estimate.q).all() else 0.0
                out.max_difference_rad = max(out.max_difference_rad, difference)
                if difference > 1e-9 and out.first_difference is None:
                    out.first_difference = index
        elif kind == "skip":
            estimator.skip(record[2])
        elif kind == "restart":
            out.live_restarts.append((index, record[1]))
            estimator.restart()
    return out


# ============================================================================ portable segments
SEGMENT_ARRAYS = "calls.npz"


def save_segment(folder: str | Path, header: dict, records: list[tuple]) -> Path:
    """Write ``records`` (pushes and skips) and their header as plain files, for a test fixture.

    Unlike the pickled calls file, the folder outlives changes of gaitsam's classes:
    ``subject.toml`` in the session format, and ``calls.npz`` of numbers and strings.
    A record list that starts right after a restart replays from a fresh estimator.
    """
    from gaitsam.session import SUBJECT_FILE, MarkerObservations

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=False)
    session = header["session"]
    session.subject.save(folder / SUBJECT_FILE)
    kinds, nows, times, names, imu, frames, starts = [], [], [], [], [], [], [0]
    for record in records:
        if record[0] not in ("push", "skip"):
            raise ValueError(f"save_segment takes pushes and skips, not {record[0]!r}: cut the records after a restart")
        m = record[2]
        frame = hasattr(m, "observations")
        kinds.append(f"{record[0]}_{'frame' if frame else 'imu'}")
        nows.append(record[1])
        times.append(m.t)
        names.append(m.camera if frame else m.unit)
        imu.append(np.zeros(6) if frame else np.concatenate([m.acc, m.gyro]))
        if frame:
            frames.append(m.observations)
        starts.append(starts[-1] + (len(m.observations) if frame else 0))
    obs = MarkerObservations.concatenate(frames) if frames else MarkerObservations.empty()
    cameras = sorted(session.cameras)
    np.savez_compressed(
        folder / SEGMENT_ARRAYS,
        kind=np.array(kinds),
        now=np.array(nows),
        t=np.array(times),
        name=np.array(names),
        imu=np.array(imu).reshape(-1, 6),
        rows=np.array(starts),
        camera_names=np.array(cameras),
        camera_poses=np.array([session.cameras[c] for c in cameras]).reshape(-1, 4, 4),
        imu_units=np.array(list(session.imu)),
        imu_to_camera_offset=np.array(session.imu_to_camera_offset or 0.0),
        belt_speed=np.array(np.nan if session.belt_speed is None else session.belt_speed),
        method=np.array(header["method"]),
        **{f"obs_{name}": getattr(obs, name) for name in MarkerObservations._COLUMNS},
    )
    return folder


def load_segment(folder: str | Path) -> tuple[dict, list[tuple]]:
    """``(header, records)`` of a folder written by :func:`save_segment` (for :func:`replay_calls`)."""
    from gaitsam.session import SUBJECT_FILE, CameraFrame, ImuSample, ImuStream, MarkerObservations, Session
    from gaitsam.subject import Subject

    folder = Path(folder)
    with np.load(folder / SEGMENT_ARRAYS) as z:
        a = {k: z[k] for k in z.files}
    obs = MarkerObservations(**{name: a[f"obs_{name}"] for name in MarkerObservations._COLUMNS})
    belt = float(a["belt_speed"])
    session = Session(
        imu={str(u): ImuStream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))) for u in a["imu_units"]},
        markers=MarkerObservations.empty(),
        subject=Subject.load(folder / SUBJECT_FILE),
        metadata={"name": folder.name},
        belt_speed=None if np.isnan(belt) else belt,
        cameras={str(c): pose for c, pose in zip(a["camera_names"], a["camera_poses"], strict=True)},
        imu_to_camera_offset=float(a["imu_to_camera_offset"]),
    )
    header = {"method": str(a["method"]), "config": None, "overrides": {}, "filtered_std": True, "session": session}
    records = []
    rows = a["rows"]
    for k, kind in enumerate(a["kind"].tolist()):
        call, what = kind.split("_")
        t, name = float(a["t"][k]), str(a["name"][k])
        if what == "frame":
            m = CameraFrame(t=t, camera=name, observations=obs.select(slice(int(rows[k]), int(rows[k + 1]))))
        else:
            m = ImuSample(t=t, unit=name, acc=a["imu"][k, :3].copy(), gyro=a["imu"][k, 3:].copy())
        now = float(a["now"][k])
        records.append(("push", now, m, None) if call == "push" else ("skip", now, m))
    return header, records
