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
WINDOW = (1400, 3000)
"""Tall enough to hold the summary, Tables I–II and the first kinematics grid."""

# The tests' headless-Chromium helper (one place for the browser's flags).
sys.path.insert(0, str(HERE.parent / "tests"))
from browser import find_chromium  # noqa: E402
from browser import screenshot as browser_screenshot  # noqa: E402


def find_browser() -> str:
    path = find_chromium()
    if path is None:
        sys.exit("no Chromium found: install it with `apt-get update && apt-get install -y chromium`")
    return path


def screenshot(browser: str, url: str, png: Path, window: tuple[int, int]) -> None:
    """One headless screenshot of ``url`` into ``png`` (a fresh profile each time)."""
    try:
        browser_screenshot(browser, url, png, window=window, webgl=True, wait_ms=5000)
    except RuntimeError as e:
        sys.exit(str(e))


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
