"""The ``panoptes`` command. Thin: each subcommand group lives in its own module with
``register(subparsers)``; packages outside panoptes (the hardware drivers) add theirs through the
entry-point group ``panoptes.cli``.

What a person sees when a command fails is ``panoptes.guard.run_guarded``'s (the lab's ``python -m``
entry points use it too, and import nothing of the CLI).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from importlib import metadata

from panoptes import __version__
from panoptes.guard import DEBUG_ENV, run_guarded

BUILTIN_COMMANDS = (
    "panoptes.cli.catalogue_cmd",
    "panoptes.cli.robot_cmd",
    "panoptes.cli.train_cmd",
    "panoptes.cli.sim",
    "panoptes.cli.report",
    "panoptes.cli.bench",
    "panoptes.cli.data_cmd",
    "panoptes.cli.checkpoint_cmd",
    "panoptes.cli.serve_cmd",
)
ENTRY_POINT_GROUP = "panoptes.cli"


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``ArgumentDefaultsHelpFormatter``, except where the default says nothing (None, False) or the
    help text already explains it ("(default: ...)"): no "(default: None)" after such a text."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "(default" in text or action.default in (None, False) or action.default is argparse.SUPPRESS:
            return text
        return super()._get_help_string(action)


class HelpfulParser(argparse.ArgumentParser):
    """Every (sub)command shows its defaults in ``--help``; nested subparsers inherit the class."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = HelpfulParser(prog="panoptes", description="Whole-body visuomotor robot learning.")
    parser.add_argument("--version", action="version", version=f"panoptes {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help=f"show the traceback of user errors too (or set {DEBUG_ENV}=1)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=HelpfulParser)
    sub.required = True
    for name in BUILTIN_COMMANDS:  # our own command groups: a failing import is a bug, and says so
        importlib.import_module(name).register(sub)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        ep.load()(sub)
    return parser


_NEGATIVE = re.compile(r"^-(\d|\.\d)")


def join_negative_values(argv: list[str]) -> list[str]:
    """``--joints -0.5,0.1`` -> ``--joints=-0.5,0.1``: argparse takes a value that starts with ``-``
    (and is not a plain number) for an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("--") and "=" not in a and i + 1 < len(argv) and _NEGATIVE.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    argv = join_negative_values(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_guarded(lambda: args.func(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
