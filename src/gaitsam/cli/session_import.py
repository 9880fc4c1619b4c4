"""``gaitsam import-session``: a session folder from raw recordings, validated.

    gaitsam import-session data/import/session_import.toml --out trial/

The recipe (TOML, format in ``docs/file-formats.md``) names the raw IMU logs with
their column mapping, the unit and IMU calibrations, the subject file, and the
camera videos with their camera files and the bracelet ids.  The IMU clocks are
moved onto the camera clock by each unit calibration's offset, the markers are
detected in the videos, and the session is validated and written atomically; it is
then summarised as ``gaitsam info`` would.  An existing folder is replaced only when
it is a session gaitsam wrote and ``--overwrite`` is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from gaitsam.io.atomic import add_overwrite_argument

    p = subparsers.add_parser(
        "import-session",
        help="build a session folder from raw IMU logs, camera videos and calibration files",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("recipe", type=Path, help="import recipe TOML (paths in it are relative to it)")
    p.add_argument("--out", type=Path, required=True, help="session folder to write")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None, help="detection progress")
    add_overwrite_argument(p, "an existing session folder")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from gaitsam.io.atomic import check_replaceable
    from gaitsam.recordings import ImportRecipe, import_session
    from gaitsam.session import Session, replaceable_session

    # Refuse a destination before the (long) detection.
    check_replaceable(args.out, replaceable=replaceable_session, overwrite=args.overwrite)
    recipe = ImportRecipe.load(args.recipe)
    session, report = import_session(recipe, progress=args.progress)
    for unit, offset in report.clock_offsets_s.items():
        print(f"{unit}: IMU clock moved by {1e3 * offset:+.2f} ms onto the camera clock")
    for video in report.videos:
        print(
            f"{video.video}: camera {video.camera}, {video.frames_read} frames, {video.observations} marker observations"
        )
        for message in video.messages:
            print(f"  warning: {message}")
    for note in report.notes:
        print(f"note: {note}")
    folder = session.save(args.out, overwrite=args.overwrite)
    summary = Session.load(folder).summary()
    print(
        f"session {session.name}: {summary['camera_frames']} camera frames, units {', '.join(session.unit_names)}; "
        f"`gaitsam info {folder}` for the details"
    )
    print(folder)
    return 0
