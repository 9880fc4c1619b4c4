"""Run the gait-analysis checks against the real reference recordings and write JSON.

Usage: python scripts/gait_reference_checks.py [--data ../shared/data] [--out scripts/results/gait_reference_checks.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gaitsam.gait import reference_checks as rc
from gaitsam.io.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data", help="../shared/data folder")
    parser.add_argument("--out", type=Path, default=REPO / "scripts" / "results" / "gait_reference_checks.json")
    args = parser.parse_args(argv)
    gdi_dir = REPO / "data" / "gdi"
    results = {
        "gdi_controls": rc.gdi_controls_check(gdi_dir / "fukuchi2018_controls_gdi9_strides.csv"),
        "gps_controls": rc.gps_controls_check(
            gdi_dir / "fukuchi2018_controls_gdi9_strides.csv", gdi_dir / "Schwartz2008.json"
        ),
    }
    if args.data.is_dir():
        results["treadmill_force_plate"] = rc.treadmill_force_plate_check(
            args.data / "treadmill" / "leg2d_rawdata_treadmill_subject7.txt"
        )
        results["treadmill_vertical_grf"] = rc.treadmill_grf_check(args.data / "treadmill" / "example_vertical_grf.csv")
        results["gaitmap"] = rc.gaitmap_check(args.data / "imu" / "gaitmap_example")
        results["c3d_events"] = rc.c3d_events_check(args.data / "c3d" / "c3dorg_gait_pig.c3d")
    else:
        print(f"{args.data} not found: only the GDI/GPS checks were run", file=sys.stderr)
    atomic_write_text(args.out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
