"""Helpers shared by the EKF benchmark, tuning and harmonic-selection scripts."""

from __future__ import annotations

import hashlib
import subprocess
import time
from pathlib import Path

from gaitsam.sim.config import SimConfigError, load_preset, preset_path

REPO = Path(__file__).resolve().parents[1]


def load_sim_config(preset: str, attempts: int = 6):
    """The preset as a SimConfig, read once (retrying while the file is mid-edit) so that
    every trial of this run uses the same simulator settings."""
    for attempt in range(attempts):
        try:
            return load_preset(preset)
        except SimConfigError:
            if attempt == attempts - 1:
                raise
            time.sleep(20)


def provenance(preset: str) -> dict:
    """Git commit, dirty files of the simulator, and the preset's SHA-1: the numbers depend on them."""

    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    try:
        sha = hashlib.sha1(preset_path(preset).read_bytes()).hexdigest()
    except (OSError, ValueError):
        sha = None
    return {
        "commit": git("rev-parse", "HEAD"),
        "uncommitted_sim_files": git("status", "--short", "src/gaitsam/sim", "src/gaitsam/presets").splitlines(),
        "preset_sha1": sha,
    }
