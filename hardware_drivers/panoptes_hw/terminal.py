"""The CLI's side of the keyboard and the screen: a terminal key reader that turns key presses into
events on a queue (drivers and sessions never read the keyboard), and a live status display."""

from __future__ import annotations

import os
import queue
import select
import sys
import termios
import threading
import tty
from collections.abc import Mapping
from enum import Enum
from typing import TextIO

from panoptes_hw.teleop import SessionState, TeleopEvent, TeleopStatus

TELEOP_KEYS: Mapping[str, TeleopEvent] = {
    "s": TeleopEvent.START,
    " ": TeleopEvent.STOP,
    "e": TeleopEvent.STOP,
    "d": TeleopEvent.DISCARD,
    "r": TeleopEvent.RECOVER,
    "q": TeleopEvent.QUIT,
}
TELEOP_HELP = "keys: s start | e or space stop+save | d discard | r reboot faulted servos | q quit | Ctrl-C abort"


class KeyReader:
    """Reads single key presses from a terminal (cbreak mode, restored on stop) and puts the mapped
    events on ``events``. Not a terminal (a pipe, CI): it reads nothing."""

    def __init__(self, events: queue.Queue, keys: Mapping[str, Enum], stream: TextIO | None = None) -> None:
        self.events = events
        self.keys = keys
        self.stream = stream if stream is not None else sys.stdin
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved: list | None = None

    @property
    def interactive(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError):
            return False

    def start(self) -> KeyReader:
        if self.interactive:
            fd = self.stream.fileno()
            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd)
            self._thread = threading.Thread(target=self._read, name="key-reader", daemon=True)
            self._thread.start()
        return self

    def _read(self) -> None:
        fd = self.stream.fileno()
        while not self._stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                key = os.read(fd, 1).decode(errors="ignore").lower()
                if key in self.keys:
                    self.events.put(self.keys[key])

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._saved is not None:
            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved)
            self._saved = None

    def __enter__(self) -> KeyReader:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class StatusDisplay:
    """Redraws a few lines in place: loop rate, recording state, episode counts, camera health."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out if out is not None else sys.stderr
        self._lines = 0
        self._tty = getattr(self.out, "isatty", lambda: False)()
        self._last_plain = ""

    def render(self, s: TeleopStatus) -> list[str]:
        bad = [c for c in s.cameras if not c.valid]
        cams = f"cameras {len(s.cameras) - len(bad)}/{len(s.cameras)} ok"
        if bad:
            cams += " | " + ", ".join(
                f"{c.camera} ({'never' if c.age_s == float('inf') else f'{c.age_s:.2f} s'})" for c in bad[:6]
            )
        state = s.state.value.upper()
        if s.state is SessionState.RECORDING:
            state += f" {s.episode_id} {s.episode_steps} steps"
        lines = [
            f"{state:<28} loop {s.loop_hz:5.1f} Hz ({s.overruns} late) | saved {s.episodes_saved} discarded {s.episodes_discarded}",
            cams,
        ]
        if s.hot_servos:
            lines.append(f"hot servos: {list(s.hot_servos)} (cool them before they shut down)")
        lines += [f"FAULT {f}" for f in s.faults]
        if s.message:
            lines.append(s.message)
        return lines

    def __call__(self, status: TeleopStatus) -> None:
        lines = self.render(status)
        if not self._tty:  # a log, not a screen: print changes only
            plain = " | ".join(lines)
            if plain != self._last_plain and status.state is not SessionState.RECORDING:
                print(plain, file=self.out, flush=True)
            self._last_plain = plain
            return
        up = f"\x1b[{self._lines}F" if self._lines else ""
        self.out.write(up + "".join(f"\x1b[2K{line}\n" for line in lines))
        self.out.write("\x1b[J")
        self.out.flush()
        self._lines = len(lines)
