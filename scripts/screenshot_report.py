"""Run ``gaitsam demo``, then screenshot its HTML report in headless Chromium.

Checks the report in a real browser (issue 9): the screenshot shows the summary,
Table I and the clinical kinematics grid.  It also times the demo, so the
"under two minutes" claim is measured here and not asserted in a test.

    .venv/bin/python scripts/screenshot_report.py                 # demo + screenshots
    .venv/bin/python scripts/screenshot_report.py --report X.html # screenshot an existing report

Writes ``scripts/results/report_screenshot.png`` (the report as a browser shows
it: summary, Tables I–II and the clinical kinematics grid) and
``scripts/results/demo_report.json`` (demo time, paths, browser version).  Chromium comes from Debian: ``apt-get install -y chromium``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
BROWSERS = ("chromium", "chromium-browser", "google-chrome")
WINDOW = (1400, 3000)
"""Tall enough to hold the summary, Tables I–II and the first kinematics grid."""
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--hide-scrollbars",
)


def find_browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    sys.exit("no Chromium found: install it with `apt-get update && apt-get install -y chromium`")


def screenshot(browser: str, url: str, png: Path, window: tuple[int, int]) -> None:
    """One headless screenshot of ``url`` into ``png`` (a fresh profile each time)."""
    png.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="gaitsam-chromium-") as profile:
        cmd = [
            browser,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={profile}",
            f"--screenshot={png}",
            f"--window-size={window[0]},{window[1]}",
            "--virtual-time-budget=5000",
            url,
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    if done.returncode != 0 or not png.is_file():
        sys.exit(f"chromium failed ({done.returncode}): {done.stderr[-2000:]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--report", type=Path, default=None, help="screenshot this report instead of running the demo")
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(tempfile.gettempdir()) / "gaitsam-screenshot-demo",
        help="demo output folder (default: a folder in the system temp dir, to keep the checkout clean)",
    )
    args = parser.parse_args()

    record: dict = {"python": sys.version.split()[0], "platform": platform.platform()}
    if args.report is None:
        if args.out.exists():
            shutil.rmtree(args.out)  # a fresh demo, so the time includes every estimator
        # The machine is shared: record its load so that the time can be read fairly.
        record["load_average_before"] = list(os.getloadavg())
        start = time.perf_counter()
        # The console script beside this interpreter: exactly what a user types.
        gaitsam = Path(sys.executable).with_name("gaitsam")
        done = subprocess.run(
            [str(gaitsam), "demo", "--out", str(args.out)],
            capture_output=True,
            text=True,
            check=False,
        )
        record["demo_wall_time_s"] = time.perf_counter() - start
        record["load_average_after"] = list(os.getloadavg())
        record["cpu_count"] = os.cpu_count()
        record["demo_exit_code"] = done.returncode
        record["demo_stdout_tail"] = [line for line in done.stdout.splitlines() if "estimating:" not in line][-14:]
        print(done.stdout)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
        report = args.out / "report.html"
    else:
        report = args.report
    if not report.is_file():
        sys.exit(f"{report}: no report to screenshot")
    browser = find_browser()
    version = subprocess.run([browser, "--version"], capture_output=True, text=True, check=False).stdout.strip()
    url = report.resolve().as_uri()
    top = RESULTS / "report_screenshot.png"
    screenshot(browser, url, top, WINDOW)
    record.update(
        {
            "report": str(report.resolve()),
            "report_bytes": report.stat().st_size,
            "browser": version,
            "screenshot": str(top),
            "window": list(WINDOW),
        }
    )
    (RESULTS / "demo_report.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
