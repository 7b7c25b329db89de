"""A scripted expert is a generator of joint-space segments, driven at the control rate.

``script`` yields ``Segment(goal, seconds)``; the expert moves its target from the previous goal to the
new one along a smooth (minimum-jerk) profile. Between segments the script reads the simulator's
privileged state, which is how the experts notice and fix their own mistakes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Segment:
    goal: np.ndarray  # joint targets (J,), model radians
    seconds: float
    label: str = ""


def min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


class ScriptedExpert(ABC):
    """``reset(model, data)`` then ``act(model, data) -> targets`` once per control tick."""

    def __init__(self, task, rng: np.random.Generator, speed: float = 1.0) -> None:
        self.task = task
        self.rng = rng
        self.speed = float(speed)  # > 1 runs the script faster
        self.done = False
        self.labels: list[str] = []  # the segments run so far, for logs and tests

    @abstractmethod
    def script(self, model, data) -> Iterator[Segment]:
        """Yield the segments; read privileged state between them."""

    def reset(self, model, data, start: np.ndarray) -> None:
        self._gen = self.script(model, data)
        self._q = np.asarray(start, dtype=float).copy()
        self._seg: Segment | None = None
        self._t0 = float(data.time)
        self._q0 = self._q.copy()
        self.done = False
        self.labels = []

    def act(self, model, data) -> np.ndarray:
        t = float(data.time)
        while not self.done and (self._seg is None or t >= self._t0 + self._seg.seconds):
            if self._seg is not None:
                self._q = np.asarray(self._seg.goal, dtype=float)
                self._t0 = self._t0 + self._seg.seconds
            try:
                seg = next(self._gen)
            except StopIteration:
                self.done = True
                self._seg = None
                break
            self._seg = Segment(np.asarray(seg.goal, dtype=float), max(seg.seconds / self.speed, 1e-3), seg.label)
            self._q0 = self._q.copy()
            self._t0 = max(self._t0, t - 1e-9) if self._seg is not None else t
            self.labels.append(seg.label)
        if self.done or self._seg is None:
            return self._q.copy()
        s = min_jerk((t - self._t0) / self._seg.seconds)
        return self._q0 + (self._seg.goal - self._q0) * s

    def jitter(self, seconds: float, spread: float = 0.15) -> float:
        """Randomise a duration, so demonstrations vary in timing."""
        return float(seconds * self.rng.uniform(1 - spread, 1 + spread))
