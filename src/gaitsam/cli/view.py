"""``gaitsam view``: the trial in 3D in the browser, from a results folder.

    gaitsam view results/walk/batch                  # writes results/walk/batch-view.html and opens it
    gaitsam view results/walk/batch --start 2 --end 8 --rate 60 --out walk.html --no-browser

The skeleton moves with the estimate; the units and their markers, the markers the
cameras saw, the cameras and the floor are drawn, with the estimate's uncertainty as
ellipsoids.  The page is one file that works offline (MeshCat, Pinocchio's viewer,
inlined); its controls have play, pause and a time slider.
"""

from __future__ import annotations

import argparse
import webbrowser
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="open a results folder as an interactive 3D animation in the browser",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("results", type=Path, help="a results folder written by `gaitsam run`")
    p.add_argument("--session", type=Path, default=None, help="the session folder (default: from the provenance)")
    p.add_argument("--out", type=Path, default=None, help="HTML file (default: <results>-view.html beside the folder)")
    p.add_argument("--start", type=float, default=None, help="first trial time shown (s)")
    p.add_argument("--end", type=float, default=None, help="last trial time shown (s)")
    p.add_argument("--rate", type=float, default=30.0, help="animation frames per second (default 30)")
    p.add_argument("--sigma", type=float, default=2.0, help="uncertainty ellipsoids in standard deviations")
    p.add_argument("--no-browser", action="store_true", help="only write the page")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file that is not a gaitsam view page")
    p.set_defaults(func=main)


def find_session(results, session_folder: Path | None):
    """The session of a results folder (``--session``, else its provenance), or None."""
    from gaitsam.session import Session

    if session_folder is None:
        recorded = results.provenance.get("inputs", {}).get("session_folder")
        if recorded and (Path(recorded) / "session.toml").is_file():
            session_folder = Path(recorded)
    return Session.load(session_folder) if session_folder is not None else None


def check_view_destination(out: Path, *, overwrite: bool) -> Path:
    """A page ``gaitsam view`` wrote before is replaced; any other existing file only with ``overwrite``."""
    from gaitsam.io.atomic import check_new_file
    from gaitsam.report.scene3d import GENERATOR

    if out.is_file() and not out.is_symlink():
        with out.open("rb") as f:
            head = f.read(512)
        if f'content="{GENERATOR}"'.encode() in head:
            return out
    return check_new_file(out, overwrite=overwrite)


def main(args: argparse.Namespace) -> int:
    from gaitsam.cli import CliError
    from gaitsam.io.atomic import atomic_write_text
    from gaitsam.report.scene3d import build_scene, legend_text, scene_html
    from gaitsam.results import RunResults

    if not args.results.is_dir():
        raise CliError(f"{args.results}: not a results folder (give a folder written by `gaitsam run`)")
    if args.rate <= 0 or args.sigma <= 0:
        raise CliError("--rate and --sigma must be positive")
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise CliError(f"--end ({args.end:g} s) must be later than --start ({args.start:g} s)")
    folder = args.results.resolve()
    # Never inside the results folder: an extra file would break its checksum manifest.
    out = args.out or folder.parent / f"{folder.name}-view.html"
    check_view_destination(out, overwrite=args.overwrite)
    results = RunResults.load(args.results)
    session = find_session(results, args.session)
    if session is None:
        print("gaitsam view: session folder not found (pass --session): observed markers and cameras are left out")
    subject = session.subject if session is not None else None
    if subject is None:
        from gaitsam.subject import Subject

        subject = Subject()
        print("gaitsam view: drawing the default subject's skeleton (the session gives the calibrated one)")
    scene = build_scene(
        results.trajectory,
        subject,
        session,
        rate_hz=args.rate,
        t_start=args.start,
        t_end=args.end,
        sigma=args.sigma,
    )
    title = f"{results.provenance.get('inputs', {}).get('session_name') or folder.parent.name} — {results.method}"
    legend = legend_text(subject.name, results.method, args.sigma, results.trajectory.q_cov is not None)
    atomic_write_text(out, scene_html(scene, title=title, legend=legend))
    for note in scene.notes:
        print(f"gaitsam view: {note}")
    print(out)
    if not args.no_browser:
        webbrowser.open(Path(out).resolve().as_uri())
    return 0
