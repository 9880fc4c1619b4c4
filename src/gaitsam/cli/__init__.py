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
import sys
from collections.abc import Sequence

from gaitsam import __version__

SUBCOMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "info",
    "model",
    "simulate",
    "run",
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
    """An error for the user: printed without a traceback, exit code 2."""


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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CliError as e:
        print(f"gaitsam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as e:
        # Library errors carry the file, field and fix in their message.
        print(f"gaitsam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
