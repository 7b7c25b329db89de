"""SIGINT and SIGTERM, held back while a bus transaction is on the wire.

A Python signal handler runs between two bytecodes of the main thread, which may be in the middle
of a dynamixel-sdk transaction: half a packet written, or the replies of a sync read still coming
in. Raising there leaves the SDK's port marked "in use" and stale bytes on the line, so the
torque-off that follows can fail. With ``install()``, a signal that arrives inside ``held(...)``
is remembered and raised as ``Interrupted`` when the outermost held section ends; outside one it
is raised at once, like Ctrl-C. Only the main thread's sections count (signals are only ever
handled there).

``Interrupted`` is a ``KeyboardInterrupt`` (so ``except KeyboardInterrupt`` still sees it) that
knows its signal: ``exit_code`` is 130 for SIGINT and 143 for SIGTERM.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass

from panoptes import signals

HANDLED = (signal.SIGINT, signal.SIGTERM)


class Interrupted(signals.Interrupted):
    """panoptes' own ``Interrupted`` (so ``panoptes``' command line reports it and exits 130/143
    the same way), raised by this module's handler."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)


@dataclass
class Landing:
    """Where the latest signal arrived: ``inside`` names the held section (a bus transaction),
    or is empty when none was in progress. Tests read it to know where their signals landed."""

    signum: int = 0
    inside: str = ""
    count: int = 0


class _State:
    depth = 0
    what: list[str] = []
    pending: int | None = None
    installed = False


landing = Landing()


def exit_code(error: BaseException) -> int:
    """The exit status for an interrupt: 130 (SIGINT, Ctrl-C) or 143 (SIGTERM)."""
    return error.exit_code if isinstance(error, Interrupted) else 130


def _handler(signum: int, frame) -> None:
    landing.signum, landing.inside, landing.count = signum, _State.what[-1] if _State.what else "", landing.count + 1
    if _State.depth > 0:
        if _State.pending is None:
            _State.pending = signum
        return
    _State.pending = None
    raise Interrupted(signum)


def install() -> None:
    """Handle SIGINT and SIGTERM as above (from the main thread; elsewhere it does nothing)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for s in HANDLED:
        signal.signal(s, _handler)
    _State.installed = True


def installed() -> bool:
    return _State.installed and signal.getsignal(signal.SIGINT) is _handler


def pending() -> int | None:
    return _State.pending


def deliver_pending() -> None:
    """Raise the signal held back, if any (outside every held section)."""
    if _State.depth == 0 and _State.pending is not None:
        signum, _State.pending = _State.pending, None
        raise Interrupted(signum)


def clear_pending() -> None:
    _State.pending = None


class held:
    """``with held("sync read of ..."):`` the signals that arrive inside wait for its end. With
    ``deliver=False`` they keep waiting after it (for ``deliver_pending``)."""

    __slots__ = ("what", "deliver", "active")

    def __init__(self, what: str, *, deliver: bool = True) -> None:
        self.what = what
        self.deliver = deliver
        self.active = False

    def __enter__(self) -> held:
        if threading.current_thread() is threading.main_thread():
            self.active = True
            _State.depth += 1  # first: a signal from here on is held back
            _State.what.append(self.what)
        return self

    def __exit__(self, *exc) -> None:
        if not self.active:
            return
        _State.what.pop()
        _State.depth -= 1  # last: a signal up to here is held back, then delivered below
        if self.deliver:
            deliver_pending()
