"""SIGINT and SIGTERM: stop at a safe point, keep what is finished, exit 130 or 143.

``handle_signals()`` (the CLI and the ``make demo``/``make ablations`` entry points wrap their work in
it) turns both signals into ``Interrupted``, a ``KeyboardInterrupt``, so every place that already
stops cleanly on Ctrl-C (collection keeps its committed episodes, evaluation its finished rollouts)
does the same on a scheduler's SIGTERM, and the exit status says which signal it was.

Training cannot stop at an arbitrary bytecode (half an optimiser step, the EMA swapped in for
validation), so ``train()`` runs the fit inside ``deferred()``: the first signal only sets a flag that
the training callback reads after the step in flight (it saves a checkpoint and raises
``StopRequested``); a second signal raises ``StopRequested`` at once.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(signum: int) -> int:
    """The shell's convention: 128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class Interrupted(KeyboardInterrupt):
    """The process was asked to stop. ``kept`` lists what was saved, ``resume`` how to continue."""

    def __init__(self, signum: int = signal.SIGINT, *, kept: list[str] | None = None, resume: str | None = None):
        super().__init__(signal_name(signum))
        self.signum = int(signum)
        self.kept = list(kept or [])
        self.resume = resume

    @property
    def exit_code(self) -> int:
        return exit_code(self.signum)


class StopRequested(BaseException):
    """Raised inside a training fit at a safe point after a signal. A ``BaseException`` but not a
    ``KeyboardInterrupt``: Lightning turns a KeyboardInterrupt into ``sys.exit(1)``, and
    ``except Exception`` blocks must not swallow it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = int(signum)


class _State:
    pending: int | None = None  # the first signal received while deferred
    deferring: int = 0
    holding: int = 0  # depth of held() blocks


_state = _State()


def pending() -> int | None:
    """The signal received inside ``deferred()`` and not yet acted on, or None."""
    return _state.pending


def _handler(signum: int, frame) -> None:
    if _state.deferring:
        if _state.pending is None:
            _state.pending = signum
            return
        raise StopRequested(signum)  # asked twice: stop now
    raise Interrupted(signum)


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise ``Interrupted`` (or defer, inside ``deferred()``) for the block.
    Only the main thread can install handlers; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in SIGNALS}
    for s in SIGNALS:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Inside, a first SIGINT/SIGTERM is recorded (``pending()``) instead of raised."""
    with handle_signals():
        _state.deferring += 1
        _state.pending = None
        try:
            yield
        finally:
            _state.deferring -= 1


@contextlib.contextmanager
def held() -> Iterator[None]:
    """A block a signal must not cut in two (an episode's shard, sidecar and manifest): a SIGINT or
    SIGTERM that arrives inside is delivered when the block ends, to the handler that was there
    before (``Interrupted`` under ``handle_signals()``, KeyboardInterrupt or the default action
    otherwise). Inside ``deferred()`` the signal is already only recorded, so this adds nothing.
    SIGKILL cannot be held: the writer's recovery on the next open covers it."""
    old = {s: signal.getsignal(s) for s in SIGNALS}
    outermost = not (_state.deferring or _state.holding)
    if threading.current_thread() is not threading.main_thread() or not outermost or None in old.values():
        _state.holding += 1
        try:
            yield
        finally:
            _state.holding -= 1
        return
    got: list[int] = []
    for s in SIGNALS:
        signal.signal(s, lambda signum, frame: got.append(signum))
    _state.holding += 1
    try:
        yield
    finally:
        _state.holding -= 1
        for s, h in old.items():
            signal.signal(s, h)
        if got:
            signal.raise_signal(got[0])


def clear() -> None:
    _state.pending = None
