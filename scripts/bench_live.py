"""Benchmark of the live chain (issue 17): replayed sessions through ``gaitsam live`` over loopback LSL.

Stage 1, ``prepare``: simulated ``paper2021`` sessions with the cameras at 1280×720
(focal length scaled with the width, so the field of view is the preset's), and their
rendered videos (``gaitsam.sim.video``), cached in ``--work``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

WORK = Path("/tmp/gaitsam-bench-live")
IMAGE_SIZE = (1280, 720)


def preset_720p():
    """paper2021 with 1280×720 cameras (same field of view)."""
    from gaitsam.sim import load_preset

    config = load_preset("paper2021")
    cameras = []
    for camera in config.cameras:
        scale = IMAGE_SIZE[0] / camera.image_size[0]
        cameras.append(dataclasses.replace(camera, image_size=IMAGE_SIZE, focal_px=camera.focal_px * scale))
    return dataclasses.replace(config, cameras=cameras)


def prepare_session(work: Path, seed: int, duration: float) -> Path:
    """The simulated session of ``seed`` with its videos (cached: reused when complete)."""
    from gaitsam.sim.simulate import Simulator
    from gaitsam.sim.video import VIDEOS_FOLDER, write_session_videos

    folder = work / f"paper2021_720p_seed{seed}_{duration:g}s"
    if (folder / VIDEOS_FOLDER).is_dir() and (folder / "session.toml").is_file():
        return folder
    simulator = Simulator(preset_720p(), seed=seed)
    session = simulator.simulate(duration, name=folder.name)
    session.save(folder)
    start = time.perf_counter()
    write_session_videos(simulator, session, folder)
    print(f"{folder}: videos rendered in {time.perf_counter() - start:.0f} s", flush=True)
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="stage", required=True)
    p = sub.add_parser("prepare", help="simulate and render the sessions")
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--duration", type=float, default=310.0)
    p.add_argument("--work", type=Path, default=WORK)
    args = parser.parse_args()
    if args.stage == "prepare":
        for seed in args.seeds:
            print(prepare_session(args.work, seed, args.duration))


if __name__ == "__main__":
    main()
