"""A real headless Chromium driven through ``chromedriver`` (W3C WebDriver over HTTP), for live pages.

``tests/browser.py`` takes a screenshot of a page after a budget of virtual time; a
page that streams (the live view) needs real time and questions asked of it while it
runs: how many updates it drew in two seconds.  Only the standard library is used:
chromedriver listens on a free loopback port, and a session is a few JSON requests.
:func:`chromium_or_skip` skips a test, with the reason, where Debian's ``chromium`` or
``chromium-driver`` is absent.
"""

from __future__ import annotations

import base64
import json
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from browser import BASE_FLAGS, find_chromium

FLAGS = [*BASE_FLAGS, "--window-size=1200,800"]


def chromium_or_skip() -> tuple[str, str]:
    """``(chromium, chromedriver)``; skips the calling test with the reason when either is absent."""
    binary = find_chromium()
    driver = shutil.which("chromedriver")
    if binary is None or driver is None:
        pytest.skip("headless Chromium and chromedriver not found (apt-get install -y chromium chromium-driver)")
    return binary, driver


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Chromium:
    """One headless Chromium session (a context manager)."""

    def __init__(self, binary: str, driver: str) -> None:
        self.port = _free_port()
        self.driver = subprocess.Popen(
            [driver, f"--port={self.port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        self.base = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                if self._request("GET", "/status")["value"]["ready"]:
                    break
            except (urllib.error.URLError, ConnectionError, KeyError):
                pass
            if time.monotonic() > deadline or self.driver.poll() is not None:
                self.driver.kill()
                pytest.skip("chromedriver did not start within 30 s")
            time.sleep(0.1)
        capabilities = {"browserName": "chrome", "goog:chromeOptions": {"binary": binary, "args": FLAGS}}
        reply = self._request("POST", "/session", {"capabilities": {"alwaysMatch": capabilities}})
        self.session = reply["value"]["sessionId"]

    def _request(self, method: str, path: str, body: dict | None = None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(
            self.base + path, data=data, method=method, headers={"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(request, timeout=60) as response:
            return json.loads(response.read() or b"{}")

    def get(self, url: str) -> None:
        self._request("POST", f"/session/{self.session}/url", {"url": url})

    def execute(self, script: str, *args):
        """Run ``script`` (a function body; ``return`` gives the value) in the page."""
        body = {"script": script, "args": list(args)}
        return self._request("POST", f"/session/{self.session}/execute/sync", body)["value"]

    def screenshot(self, path: str | Path) -> Path:
        png = self._request("GET", f"/session/{self.session}/screenshot")["value"]
        Path(path).write_bytes(base64.b64decode(png))
        return Path(path)

    def close(self) -> None:
        try:
            self._request("DELETE", f"/session/{self.session}")
        except (urllib.error.URLError, ConnectionError):
            pass
        self.driver.terminate()
        try:
            self.driver.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.driver.kill()

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
