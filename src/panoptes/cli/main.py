"""The ``panoptes`` command. Thin: each subcommand group lives in its own module with
``register(subparsers)``; packages outside panoptes (the hardware drivers) add theirs through the
entry-point group ``panoptes.cli``."""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib import metadata

BUILTIN_COMMANDS = (
    "panoptes.cli.catalogue_cmd",
    "panoptes.cli.robot_cmd",
    "panoptes.cli.train_cmd",
    "panoptes.cli.sim",
    "panoptes.cli.report",
    "panoptes.cli.bench",
    "panoptes.cli.data_cmd",
    "panoptes.cli.checkpoint_cmd",
)
ENTRY_POINT_GROUP = "panoptes.cli"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="panoptes", description="Whole-body visuomotor robot learning.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in BUILTIN_COMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:  # a real missing dependency inside the module: say so
                raise
            continue  # a command group not built yet
        module.register(sub)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        ep.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
