"""``gaitsam model``: print the 18-DoF model of a subject and write it as URDF."""

from __future__ import annotations

import argparse
from pathlib import Path

from gaitsam.io.atomic import add_overwrite_argument, check_new_file
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "model",
        help="print the lower-limb model of a subject and write a URDF",
        description="Build the paper's 7-segment, 18-DoF model from a subject file, print its joints and "
        "frames, and write a URDF that standard viewers (RViz, meshcat, MeshLab via urdf tools) can load.",
    )
    p.add_argument("--subject", type=Path, help="subject TOML (default: the built-in average adult)")
    p.add_argument("--urdf", type=Path, help="where to write the URDF (default: <subject name>.urdf)")
    p.add_argument("--write-default-subject", type=Path, metavar="FILE", help="write the default subject TOML and exit")
    add_overwrite_argument(p, "the URDF or subject file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.write_default_subject:
        path = Subject().save(check_new_file(args.write_default_subject, overwrite=args.overwrite))
        print(f"wrote {path}")
        return 0
    subject = Subject.load(args.subject) if args.subject else Subject()
    urdf = check_new_file(args.urdf or Path(f"{subject.name}.urdf"), overwrite=args.overwrite)
    model = LowerLimbModel(subject)
    print(model.describe())
    model.write_urdf(urdf)
    print(f"wrote {urdf}")
    return 0
