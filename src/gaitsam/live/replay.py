"""``gaitsam replay``: a recorded or simulated session published as live LSL streams, at real-time pace.

The whole live chain can then be tried without hardware: ``gaitsam live`` reads the
replay as it would read the lab's devices.

- Each unit's IMU samples go out on their own LSL stream (``<prefix>_imu_<unit>``,
  6 channels in SI), each sample when it is due.
- Each camera's video (``videos/<camera>.avi`` in the session folder, as ``gaitsam
  simulate --video`` renders them, with their ``.timestamps.csv`` sidecars and ``.yml``
  calibrations) is played by frame triggers: a stream ``<prefix>_frames_<camera>`` with
  one sample per frame, its value the frame's number in the video and its timestamp
  the frame's capture time, sent when the frame is due.  The camera worker of
  ``gaitsam live`` decodes that frame when its trigger arrives, as camera-sync software
  delivers frames with their times.  (A USB camera cannot be faked without a kernel
  video device; the triggers keep the frame times exact, and the decoding and the
  detection happen in the live process, where they would with real cameras.)

The session's times are kept: a sample at session time t is stamped ``lsl_t0 + t`` on
the LSL clock, with ``lsl_t0`` chosen once every stream has a consumer.
:meth:`ReplayPublisher.write_lab_config` writes the lab config that reads this replay.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from gaitsam.io.atomic import atomic_write_text
from gaitsam.session import SUBJECT_FILE, Session

VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov")
LEAD_TIME_S = 0.5
"""Between the moment every stream has a consumer and the first sample."""
LATE_PUSH_S = 0.002
"""A sample pushed this long after it was due counts as behind schedule."""


class ReplayError(ValueError):
    """A session that cannot be replayed (no videos, a video without its timestamps...)."""


LAB_CONFIG_HEADER = "# written by `gaitsam replay`: the lab config with which `gaitsam live` reads the replay\n"
"""First line of every lab config the replay writes: how it knows a file it may replace."""


def check_lab_config_path(path: str | Path) -> Path:
    """``path`` as a lab config output: absent, or a lab config an earlier replay wrote.

    Anything else (a lab's own config, any other file) is refused: gaitsam replaces only
    what it wrote.
    """
    path = Path(path)
    if path.is_dir():
        raise ReplayError(f"{path}: is a folder; give --lab-config the path of a .toml file")
    if path.exists():
        with open(path, encoding="utf-8", errors="replace") as f:
            first = f.readline()
        if first != LAB_CONFIG_HEADER:
            raise ReplayError(
                f"{path}: exists and was not written by `gaitsam replay`; gaitsam replaces only its own files: "
                "choose another --lab-config path"
            )
    return path


@dataclass
class ReplayCamera:
    """One camera's video, its frame times and its calibration file."""

    name: str
    video: Path
    calibration: Path
    t: np.ndarray


def default_videos_folder(session_folder: Path) -> Path:
    from gaitsam.sim.video import VIDEOS_FOLDER

    return Path(session_folder) / VIDEOS_FOLDER


def find_videos(session: Session, folder: Path) -> dict[str, ReplayCamera]:
    """One replayable video per camera of ``session`` in ``folder`` (with sidecar and calibration)."""
    from gaitsam.vision.video import read_timestamps_csv, sidecar_path

    out = {}
    problems = []
    for name in session.cameras or session.markers.camera_names():
        video = next((folder / f"{name}{s}" for s in VIDEO_SUFFIXES if (folder / f"{name}{s}").is_file()), None)
        if video is None:
            problems.append(
                f"{folder}: no video of camera {name!r} ({name}.avi); render them with `gaitsam simulate --video`, "
                "or give --videos"
            )
            continue
        sidecar = sidecar_path(video)
        calibration = folder / f"{name}.yml"
        if not sidecar.is_file():
            problems.append(f"{sidecar}: not found; a replayed video needs its frame times (columns frame,t)")
            continue
        if not calibration.is_file():
            problems.append(f"{calibration}: not found; the camera's calibration (with its pose in R0) goes beside it")
            continue
        out[name] = ReplayCamera(name, video, calibration, read_timestamps_csv(sidecar))
    if problems:
        raise ReplayError("\n".join(problems))
    return out


class ReplayPublisher:
    """Publish a session as LSL streams at real-time pace (module docstring).

    Parameters
    ----------
    session_folder : path
    videos : path, optional
        Folder of the camera videos (default ``<session>/videos``).
    cameras : bool
        False publishes the IMU streams only.
    prefix : str
        Stream names start with it.
    start_s, duration_s : float, optional
        Replay only that part of the session (session time).

    Attributes (after :meth:`run`)
    -------------------------------
    lsl_t0_ : float
        The LSL time of session time 0.
    published_ : dict of str to int
        Samples pushed per stream.
    """

    def __init__(
        self,
        session_folder: str | Path,
        *,
        videos: str | Path | None = None,
        cameras: bool = True,
        prefix: str = "gaitsam_replay",
        start_s: float = 0.0,
        duration_s: float | None = None,
    ) -> None:
        self.session_folder = Path(session_folder)
        self.session = Session.load(self.session_folder)
        self.prefix = prefix
        self.videos_folder = Path(videos) if videos is not None else default_videos_folder(self.session_folder)
        self.cameras = find_videos(self.session, self.videos_folder) if cameras else {}
        t_first = min([float(s.t[0]) for s in self.session.imu.values() if len(s)])
        self.start_s = max(float(start_s), t_first)
        self.end_s = np.inf if duration_s is None else self.start_s + float(duration_s)

    def imu_stream_name(self, unit: str) -> str:
        return f"{self.prefix}_imu_{unit}"

    def frame_stream_name(self, camera: str) -> str:
        return f"{self.prefix}_frames_{camera}"

    # ------------------------------------------------------------------ the lab config
    def write_lab_config(
        self,
        path: str | Path,
        *,
        session_out: str | Path,
        api_config: str | Path | None = None,
        method: str = "fixed-lag",
    ) -> Path:
        """The lab config with which ``gaitsam live`` reads this replay (paths absolute)."""
        s = self.session
        session: dict = {
            "folder": str(Path(session_out).resolve()),
            "subject": str((self.session_folder / SUBJECT_FILE).resolve()),
            "name": Path(session_out).name,
            "description": f"live replay of {self.session_folder.resolve()}",
        }
        if s.belt_speed is not None:
            session["belt_speed"] = float(s.belt_speed)
        if s.imu_to_camera_offset is not None:
            session["imu_to_camera_offset"] = float(s.imu_to_camera_offset)
        doc: dict = {"session": session, "method": {"name": method}}
        if api_config is not None:
            # A loopback config keeps the replay and the live chain on one computer, one clock.
            doc["lsl"] = {"api_config": str(Path(api_config).resolve()), "clock_sync": False}
        doc["imu"] = {u: {"stream": self.imu_stream_name(u)} for u in s.imu}
        doc["cameras"] = {
            name: {
                "calibration": str(cam.calibration.resolve()),
                "source": str(cam.video.resolve()),
                "frame_stream": self.frame_stream_name(name),
            }
            for name, cam in self.cameras.items()
        }
        check_lab_config_path(path)
        return atomic_write_text(path, LAB_CONFIG_HEADER + tomli_w.dumps(doc))

    # ------------------------------------------------------------------ publishing
    def _events(self):
        """``(t, kind, name, payload)`` of everything to publish, in time order (IMU first at a tie)."""
        sources = []
        for unit, stream in self.session.imu.items():
            keep = (stream.t >= self.start_s) & (stream.t <= self.end_s)
            values = np.hstack([stream.acc, stream.gyro])[keep].tolist()
            sources.append(_tagged(stream.t[keep].tolist(), 0, unit, values))
        for name, cam in self.cameras.items():
            index = np.flatnonzero((cam.t >= self.start_s) & (cam.t <= self.end_s))
            sources.append(_tagged(cam.t[index].tolist(), 1, name, [[int(k)] for k in index]))
        return heapq.merge(*sources, key=lambda e: (e[0], e[1]))

    def run(self, *, wait_for_consumers_s: float = 60.0, stop=None, say=print) -> dict:
        """Create the outlets, wait for consumers, publish everything at its time; returns a summary.

        ``stop`` (a ``threading.Event``) ends the replay early.
        """
        from gaitsam.live import lsl

        rates = self.session.summary()["streams"]
        outlets = {}
        for unit in self.session.imu:
            rate = rates[f"imu_{unit}"]["rate_hz"] or 100.0
            outlets[(0, unit)] = lsl.imu_outlet(self.imu_stream_name(unit), unit, rate)
        for name, cam in self.cameras.items():
            rate = 1.0 / float(np.median(np.diff(cam.t))) if cam.t.size > 1 else 60.0
            outlets[(1, name)] = lsl.frame_outlet(self.frame_stream_name(name), name, rate, video=str(cam.video))
        say(f"gaitsam replay: {len(outlets)} stream(s) ready; waiting for consumers (up to {wait_for_consumers_s:g} s)")
        deadline = time.monotonic() + wait_for_consumers_s
        for key, outlet in outlets.items():
            if not outlet.wait_for_consumers(max(0.0, deadline - time.monotonic())):
                raise lsl.LslError(
                    f"nobody subscribed to {key[1]!r} within {wait_for_consumers_s:g} s; start `gaitsam live` with "
                    "the replay's lab config (and the same lsl_api.cfg)"
                )
        self.lsl_t0_ = lsl.local_clock() + LEAD_TIME_S - self.start_s
        say(f"publishing from t = {self.start_s:.2f} s (LSL time {self.lsl_t0_ + self.start_s:.3f})")
        published = dict.fromkeys((name for _, name in outlets), 0)
        lateness: list[float] = []
        stopped = False
        for t, kind, name, payload in self._events():
            if stop is not None and stop.is_set():
                stopped = True
                break
            due = self.lsl_t0_ + t
            wait = due - lsl.local_clock()
            if wait > 0:
                time.sleep(wait)
            lateness.append(lsl.local_clock() - due)
            outlets[(kind, name)].push_sample(payload, due)
            published[name] += 1
        # Let the last samples reach the inlets before the outlets go away.
        time.sleep(0.5)
        late = np.asarray(lateness)
        behind = late[late > LATE_PUSH_S]
        self.published_ = published
        return {
            "session": str(self.session_folder.resolve()),
            "lsl_t0": self.lsl_t0_,
            "start_s": self.start_s,
            "stopped": stopped,
            "published": published,
            "late_pushes": int(behind.size),
            "lateness_ms": {
                "p50": float(np.percentile(late, 50) * 1e3) if late.size else 0.0,
                "p95": float(np.percentile(late, 95) * 1e3) if late.size else 0.0,
                "max": float(late.max() * 1e3) if late.size else 0.0,
            },
        }


def _tagged(times: list[float], kind: int, name: str, payloads: list):
    """``(t, kind, name, payload)`` tuples of one stream (a function, so each stream keeps its own name)."""
    return ((t, kind, name, p) for t, p in zip(times, payloads, strict=True))
