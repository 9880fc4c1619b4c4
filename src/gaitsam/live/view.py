"""The live view: the current skeleton and the last seconds of the main angles, in a browser.

A small HTTP server (loopback by default) serves one page, ``view.html``, and a
Server-Sent Events stream ``/events`` at ``rate_hz`` (20 per second by default).  Each
event carries the newest estimate's skeleton (joint centres, heels and toes from the
model's forward kinematics, in R0) and the angle samples since the previous event
(hip, knee and ankle flexion of both sides, clinical signs, degrees); the page keeps
the last ``history_s`` seconds and draws the skeleton from the side and from the front.
``/state`` gives the same as one JSON document.

The page counts what it draws in ``window.gaitsamView`` (events received, frames
drawn, the newest time), which the browser test reads.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources

import numpy as np

from gaitsam.conventions import COORDINATE_INDEX, opensim_to_clinical

ANGLES: tuple[tuple[str, str], ...] = (
    ("hip_flexion_r", "hip flexion R"),
    ("hip_flexion_l", "hip flexion L"),
    ("knee_angle_r", "knee flexion R"),
    ("knee_angle_l", "knee flexion L"),
    ("ankle_angle_r", "ankle dorsiflexion R"),
    ("ankle_angle_l", "ankle dorsiflexion L"),
)
"""The angles the view plots (clinical signs: flexion and dorsiflexion positive)."""
_ANGLE_INDEX = np.array([COORDINATE_INDEX[name] for name, _ in ANGLES])

SKELETON_POINTS: tuple[str, ...] = (
    "mid_asis",
    "hip_centre_r",
    "knee_centre_r",
    "ankle_centre_r",
    "heel_r_point",
    "toe_r",
    "hip_centre_l",
    "knee_centre_l",
    "ankle_centre_l",
    "heel_l_point",
    "toe_l",
)
"""Model frames drawn, joined as in :data:`SKELETON_LINKS`."""
SKELETON_LINKS: tuple[tuple[int, int], ...] = (
    (0, 1), (0, 6), (1, 6),
    (1, 2), (2, 3), (3, 4), (4, 5), (5, 3),
    (6, 7), (7, 8), (8, 9), (9, 10), (10, 8),
)  # fmt: skip


class LiveView:
    """The browser view of a live session (module docstring).

    Parameters
    ----------
    subject : Subject
        For the forward kinematics of the skeleton.
    history_s : float
        Seconds of angles the page keeps.
    rate_hz : float
        Events per second sent to each page.
    """

    def __init__(self, subject, *, history_s: float = 5.0, rate_hz: float = 20.0) -> None:
        from gaitsam.model import LowerLimbModel

        self.model = LowerLimbModel(subject)
        self.history_s = float(history_s)
        self.rate_hz = float(rate_hz)
        self._lock = threading.Lock()
        self._latest: tuple[float, np.ndarray] | None = None
        self._angles: deque[tuple[float, list[float]]] = deque()
        self._count = 0  # angle samples ever added: events send those after a client's last one
        self._server: ThreadingHTTPServer | None = None
        self._closed = threading.Event()
        self.url = ""

    # ------------------------------------------------------------------ data
    def update(self, t: float, q: np.ndarray) -> None:
        """The newest estimate (session time, 18 coordinates in SI, OpenSim signs)."""
        angles = np.rad2deg(opensim_to_clinical(np.asarray(q, dtype=float))[_ANGLE_INDEX])
        with self._lock:
            self._latest = (float(t), np.array(q, dtype=float))
            self._angles.append((float(t), [round(float(a), 2) for a in angles]))
            self._count += 1
            while self._angles and self._angles[0][0] < t - self.history_s:
                self._angles.popleft()

    def skeleton(self, q: np.ndarray) -> list[list[float]]:
        """Points of :data:`SKELETON_POINTS` in R0 (m), for ``q``."""
        return [[round(float(x), 4) for x in self.model.frame_pose(q, name)[:3, 3]] for name in SKELETON_POINTS]

    def state(self, since: int = 0) -> tuple[dict, int]:
        """The newest skeleton and the angle samples after sample number ``since``; and the new count."""
        with self._lock:
            latest = self._latest
            count = self._count
            new = min(count - since, len(self._angles))
            angles = list(self._angles)[len(self._angles) - new :] if new > 0 else []
            skeleton = self.skeleton(latest[1]) if latest is not None else None
        return {
            "t": latest[0] if latest is not None else None,
            "skeleton": skeleton,
            "angles": angles,
            "server_time": time.time(),
        }, count

    @staticmethod
    def layout() -> dict:
        """What the page needs to draw: point names, links, angle labels, history."""
        return {
            "points": list(SKELETON_POINTS),
            "links": [list(link) for link in SKELETON_LINKS],
            "angles": [label for _, label in ANGLES],
        }

    # ------------------------------------------------------------------ server
    def serve(self, address: str = "127.0.0.1", port: int = 8765) -> str:
        """Start serving in a background thread; returns the page's URL."""
        view = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # no access log on the console
                pass

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                if path in ("/", "/index.html"):
                    self._send(HTTPStatus.OK, "text/html; charset=utf-8", view.page().encode("utf-8"))
                elif path == "/state":
                    state, _ = view.state()
                    state["layout"] = view.layout()
                    self._send(HTTPStatus.OK, "application/json", json.dumps(state).encode("utf-8"))
                elif path == "/events":
                    self._events()
                else:
                    self._send(HTTPStatus.NOT_FOUND, "text/plain", b"not found\n")

            def _send(self, status, content_type: str, body: bytes) -> None:
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _events(self) -> None:
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                since = 0
                period = 1.0 / view.rate_hz
                try:
                    self.wfile.write(f"event: layout\ndata: {json.dumps(view.layout())}\n\n".encode())
                    next_time = time.monotonic()
                    while not view._closed.is_set():
                        state, since = view.state(since)
                        self.wfile.write(f"data: {json.dumps(state)}\n\n".encode())
                        self.wfile.flush()
                        next_time += period
                        time.sleep(max(0.0, next_time - time.monotonic()))
                except (BrokenPipeError, ConnectionResetError):
                    return

        self._server = ThreadingHTTPServer((address, port), Handler)
        self._server.daemon_threads = True
        host, bound = self._server.server_address[:2]
        self.url = f"http://{host}:{bound}/"
        threading.Thread(target=self._server.serve_forever, name="gaitsam-live-view", daemon=True).start()
        return self.url

    def page(self) -> str:
        return resources.files("gaitsam.live").joinpath("view.html").read_text(encoding="utf-8")

    def close(self) -> None:
        self._closed.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
