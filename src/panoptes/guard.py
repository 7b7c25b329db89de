"""What a person sees when a command fails: ``run_guarded`` runs one command's work and turns what
escapes it into the exit status and a line or two on stderr. The ``panoptes`` command and the lab's
``python -m`` entry points (``make demo``, ``make ablations``) share it.

- a ``panoptes.errors.UserError`` (a bad config, an unknown name, a missing or broken file, a busy
  dataset, a hardware fault): ``error: <what was wrong and what to do>`` in one or two lines, exit 2;
- SIGINT / SIGTERM: what was kept and how to continue, exit 130 / 143;
- stdout closed by its reader (``| head``): nothing more, exit 141 (as SIGPIPE would);
- anything else is a bug in panoptes: its traceback and a line saying so, exit 1.

``--debug`` (or ``PANOPTES_DEBUG=1``) adds the traceback to user errors too.
"""

from __future__ import annotations

import os
import signal
import sys
import traceback
from collections.abc import Callable

from panoptes import __version__, signals
from panoptes.errors import UserError

DEBUG_ENV = "PANOPTES_DEBUG"
USER_ERROR_EXIT = 2
BUG_EXIT = 1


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
