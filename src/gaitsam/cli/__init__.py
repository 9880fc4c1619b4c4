"""The ``gaitsam`` command line.

Each subcommand lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a callable
taking the parsed arguments and returning an exit code.  Modules are listed in
:data:`SUBCOMMAND_MODULES`; a module that is not there yet is simply absent, so
the command line only ever offers what exists.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path

from gaitsam import __version__

SUBCOMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "info",
    "model",
    "simulate",
    "run",
    "live",
    "replay",
    "compare",
    "report",
    "gait",
    "vision",
    "calibrate",
    "bench",
    "view",
    "export",
    "session_import",
)


class CliError(Exception):
    """An error for the user: printed without a traceback, exit code 2.

    Every other exception is caught by the same boundary (:func:`main`): gaitsam's
    own ``ValueError`` subclasses print their message (file, field, fix), anything
    else its type and the command's inputs; ``--debug`` adds the traceback.
    """


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gaitsam",
        description="Gait kinematics from sparse visual-inertial units (factor graphs and the EKFs of Mallat 2021).",
    )
    parser.add_argument("--version", action="version", version=f"gaitsam {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(f"gaitsam.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"gaitsam.cli.{name}":
                continue
            raise
        module.register(subparsers)
    return parser


DEBUG_OPTION = "--debug"
"""Anywhere on the command line (or ``GAITSAM_DEBUG=1``): show the traceback of an error."""


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; every failure becomes one line per problem on stderr and exit status 2.

    The line names the file (and row or field) and the fix when the error comes from
    gaitsam's own checks; any other exception (a bug, a library's error) is named with
    its type and the command's inputs, and ``--debug`` shows its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_OPTION in argv or os.environ.get("GAITSAM_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != DEBUG_OPTION]
    parser = build_parser()
    parser.add_argument(DEBUG_OPTION, action="store_true", help="show the traceback of an error (anywhere in the line)")
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    shown = warnings.showwarning
    if not debug:
        warnings.showwarning = _one_line_warnings(args.command, shown)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"gaitsam {args.command}: stopped (Ctrl-C)", file=sys.stderr)
        return 130
    except Exception as e:  # the one error boundary: no traceback unless asked
        if debug:
            traceback.print_exc()
        for line in error_lines(e, args):
            print(f"gaitsam {args.command}: error: {line}", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = shown


_PACKAGE = Path(__file__).resolve().parents[1]
_FACTORS = _PACKAGE.parents[1] / "factors"


def _one_line_warnings(command: str, default):
    """``warnings.showwarning`` that prints gaitsam's own warnings as one line naming the command.

    A warning of gaitsam's is a message for the user (what was left out, and why), not a
    program location; those of other libraries keep Python's format.  ``--debug`` keeps it.
    """

    def show(message, category, filename, lineno, file=None, line=None):
        here = Path(filename).resolve()
        if not (here.is_relative_to(_PACKAGE) or here.is_relative_to(_FACTORS)):
            return default(message, category, filename, lineno, file, line)
        print(f"gaitsam {command}: warning: {message}", file=file or sys.stderr)

    return show


def _is_ours(error: BaseException) -> bool:
    """An error raised by gaitsam's own checks, whose message names the file, field and fix."""
    return isinstance(error, CliError) or type(error).__module__.split(".")[0] == "gaitsam"


def _inputs(args: argparse.Namespace) -> list[str]:
    """The paths the command was given (for naming them in an unexpected error)."""
    out: list[str] = []
    for key, value in vars(args).items():
        if key in ("func", "command"):
            continue
        for item in value if isinstance(value, list | tuple) else [value]:
            if isinstance(item, Path | str) and str(item) and os.path.exists(str(item)):
                out.append(str(item))
    return out


def error_lines(error: BaseException, args: argparse.Namespace) -> list[str]:
    """The message lines of ``error``: one per problem, each on a single line."""
    problems = getattr(error, "problems", None)
    lines = [str(p) for p in problems] if isinstance(problems, list) and problems else str(error).splitlines()
    lines = [" ".join(line.split()) for line in lines if line.strip()] or [type(error).__name__]
    if _is_ours(error):
        return lines
    if isinstance(error, OSError) and error.filename is not None and not isinstance(error, FileNotFoundError):
        return [f"{error.filename}: {error.strerror or error}; check the path and its permissions"]
    if isinstance(error, FileNotFoundError):
        where = f"{error.filename}: " if error.filename and str(error.filename) not in lines[0] else ""
        return [f"{where}{lines[0]}; check the path"]
    if isinstance(error, MemoryError):
        return [f"out of memory while running `gaitsam {args.command}` on {', '.join(_inputs(args)) or 'its inputs'}"]
    inputs = ", ".join(_inputs(args)) or "its inputs"
    return [
        f"{lines[0]} ({type(error).__name__}, an unexpected error of gaitsam {args.command} on {inputs}: "
        f"rerun with {DEBUG_OPTION} for the traceback and report it)"
    ]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
