"""The ``panoptes`` command. Thin: each subcommand group lives in its own module with
``register(subparsers)``; packages outside panoptes (the hardware drivers) add theirs through the
entry-point group ``panoptes.cli``.

What a person sees when a command fails (``run_guarded``):

- a ``panoptes.errors.UserError`` (a bad config, an unknown name, a missing or broken file, a busy
  dataset, a hardware fault): ``error: <what was wrong and what to do>`` in one or two lines, exit 2;
- SIGINT / SIGTERM: what was kept and how to continue, exit 130 / 143;
- stdout closed by its reader (``| head``): nothing more, exit 141 (as SIGPIPE would);
- anything else is a bug in panoptes: its traceback and a line saying so, exit 1.

``--debug`` (or ``PANOPTES_DEBUG=1``) adds the traceback to user errors too.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import signal
import sys
import traceback
from collections.abc import Callable
from importlib import metadata

from panoptes import __version__, signals
from panoptes.errors import UserError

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
DEBUG_ENV = "PANOPTES_DEBUG"
USER_ERROR_EXIT = 2
BUG_EXIT = 1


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


def debug_requested(argv: list[str] | None = None) -> bool:
    return os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes") or "--debug" in (argv or [])


def report_interrupted(e: signals.Interrupted) -> None:
    print(f"stopped by {signals.signal_name(e.signum)}", file=sys.stderr)
    for item in e.kept:
        print(f"  kept: {item}", file=sys.stderr)
    if e.resume and e.kept:
        print(f"  continue with: {e.resume}", file=sys.stderr)
    elif not e.kept:
        print("  nothing was saved yet", file=sys.stderr)


def stdout_closed() -> int:
    """The reader of our output went away (``panoptes data info DIR | head -3``): stop quietly, as a
    program killed by SIGPIPE would. Python flushes stdout again at exit; pointing it at /dev/null
    keeps that flush from raising a second BrokenPipeError (the recipe of Python's signal docs)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return signals.exit_code(signal.SIGPIPE)


def run_guarded(fn: Callable[[], int | None], *, debug: bool = False) -> int:
    """Run one command's work with the signal handlers installed and turn what escapes into the
    exit status and the lines a person sees (module docstring)."""
    debug = debug or debug_requested()
    try:
        with signals.handle_signals():
            code = int(fn() or 0)
            sys.stdout.flush()  # here, not at exit: a closed pipe is then reported as one
            return code
    except signals.Interrupted as e:
        report_interrupted(e)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return signals.exit_code(2)
    except BrokenPipeError:
        return stdout_closed()
    except UserError as e:
        if debug:
            traceback.print_exc()
        print(f"error: {e}", file=sys.stderr)
        if e.hint:
            print(f"  {e.hint}", file=sys.stderr)
        return USER_ERROR_EXIT
    except Exception:
        traceback.print_exc()
        print(
            f"\nThis is a bug in panoptes {__version__}, not something you did wrong: please report it "
            "with the traceback above and the command you ran",
            file=sys.stderr,
        )
        return BUG_EXIT


def main(argv: list[str] | None = None) -> int:
    argv = join_negative_values(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_guarded(lambda: args.func(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
