"""Progress for work that takes minutes: a tqdm bar on a terminal, plain lines elsewhere.

In a log file or CI a tqdm bar is one ever-growing line of carriage returns; there ``Progress``
prints one complete line at most every ``every_s`` seconds (and at the end) instead, with the rate
and the expected time left.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_seconds(s: float) -> str:
    s = max(0.0, s)
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


class Progress:
    def __init__(
        self, total: int, desc: str, unit: str = "it", *, every_s: float = 10.0, stream: TextIO | None = None
    ) -> None:
        self.total, self.desc, self.unit, self.every_s = total, desc, unit, every_s
        self.stream = stream or sys.stderr
        self.done = 0
        self._start = time.perf_counter()
        self._last_line = self._start
        self._bar = None
        if self.stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True)
        else:  # a log file: say at once that the work has started
            self.stream.write(self.line(self._start) + "\n")
            self.stream.flush()

    def update(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.perf_counter()
        if now - self._last_line >= self.every_s or self.done >= self.total:
            self._last_line = now
            self.stream.write(self.line(now) + "\n")
            self.stream.flush()

    def line(self, now: float | None = None) -> str:
        elapsed = (now or time.perf_counter()) - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        eta = format_seconds(left) if left == left else "?"
        return f"{self.desc}: {self.done}/{self.total} {self.unit} ({pct:.0f} %), {rate:.1f} {self.unit}/s, {eta} left"

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
