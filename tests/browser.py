"""Headless Chromium for tests: screenshot a page and read it back as pixels.

Tests that check what a person sees (the report's 3D animation, ``gaitsam view``,
a live page) open the page in a real browser and look at the screenshot::

    from browser import chromium_or_skip, screenshot

    def test_page_draws(tmp_path):
        browser = chromium_or_skip()
        rgb = screenshot(browser, tmp_path / "page.html", tmp_path / "shot.png", window=(800, 600))
        assert (rgb != rgb[0, 0]).any()

Chromium comes from Debian (``apt-get install -y chromium``); where it is absent the
test skips with that reason.  WebGL runs on SwiftShader (software), so 3D pages
render without a GPU.  Every call uses a fresh profile and no network services.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
BASE_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--hide-scrollbars",
)
WEBGL_FLAGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist")


def find_chromium() -> str | None:
    """Path of a Chromium-family browser on PATH, or None."""
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def chromium_or_skip() -> str:
    """The browser's path; skips the calling test with the reason when there is none."""
    path = find_chromium()
    if path is None:
        pytest.skip("headless Chromium not found (install it with `apt-get install -y chromium`)")
    return path


def screenshot(
    browser: str,
    page: str | Path,
    png: str | Path,
    *,
    window: tuple[int, int] = (1024, 768),
    webgl: bool = True,
    wait_ms: int = 8000,
    timeout_s: float = 120.0,
) -> np.ndarray:
    """Open ``page`` (a file path or a URL) in headless Chromium and return the screenshot.

    Parameters
    ----------
    browser : str
        From :func:`find_chromium` / :func:`chromium_or_skip`.
    page : path or str
        An HTML file, or an ``http://`` / ``file://`` URL.
    png : path
        Where the screenshot is written.
    window : (width, height)
        Viewport in CSS pixels; the screenshot has this size.
    webgl : bool
        Enable software WebGL (SwiftShader) for 3D pages.
    wait_ms : int
        Virtual time the page gets to load and draw before the shot.

    Returns
    -------
    (height, width, 3) uint8 array
        The screenshot's RGB pixels.
    """
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    url = str(page)
    if "://" not in url:
        url = Path(page).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="gaitsam-chromium-") as profile:
        cmd = [
            browser,
            *BASE_FLAGS,
            *(WEBGL_FLAGS if webgl else ()),
            f"--user-data-dir={profile}",
            f"--screenshot={png}",
            f"--window-size={window[0]},{window[1]}",
            f"--virtual-time-budget={wait_ms}",
            url,
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    if done.returncode != 0 or not png.is_file():
        raise RuntimeError(f"chromium failed ({done.returncode}) on {url}: {done.stderr[-2000:]}")
    return read_png(png)


def read_png(png: str | Path) -> np.ndarray:
    """RGB pixels (uint8) of a PNG file."""
    import cv2

    bgr = cv2.imread(str(png), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RuntimeError(f"{png}: not a readable PNG")
    return bgr[:, :, ::-1].copy()


def differs_from_background(rgb: np.ndarray, box: tuple[int, int, int, int], *, tolerance: int = 30) -> float:
    """Share of pixels in ``box`` (x0, y0, x1, y1) that differ from the image's corner colour.

    The top-left pixel is taken as the background; a pixel differs when any channel
    is more than ``tolerance`` away from it.
    """
    x0, y0, x1, y1 = box
    background = rgb[0, 0].astype(int)
    patch = rgb[max(y0, 0) : y1, max(x0, 0) : x1].astype(int)
    if patch.size == 0:
        return 0.0
    return float(np.mean(np.abs(patch - background).max(axis=-1) > tolerance))
