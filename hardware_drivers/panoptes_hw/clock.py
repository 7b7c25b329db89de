"""The wall clock behind panoptes' ``Clock`` protocol: CLOCK_MONOTONIC, which every process on the
host shares, so capture timestamps from camera processes and joint timestamps compare directly."""

from __future__ import annotations

import time


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        # Sleep most of the way, then yield-spin the last half millisecond: time.sleep overshoots
        # by up to a scheduler tick, which is what loop jitter is made of.
        while True:
            remaining = t - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(remaining - 0.0005 if remaining > 0.001 else 0)
