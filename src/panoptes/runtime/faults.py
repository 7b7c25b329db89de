"""Camera fault injection around any FrameSource: the paper's dropout and latency perturbations.

Each call to ``latest_frames`` is one step. Per camera and step, independently:
- dropout (probability ``dropout_p``): the camera fails; its frame comes back with ``valid=False``
  and a black image, as a dead capture process would report it;
- latency (probability ``latency_p``): the frame is late by a delay drawn uniformly from
  ``[latency_min_s, latency_max_s]``; the policy gets the newest frame at least that old, with its
  true (old) timestamp, and still marked valid, as a slow USB camera would deliver it.
Used by simulated evaluation and by hardware rollouts alike.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from panoptes.interfaces import Frame, FrameSource


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    dropout_p: float = 0.0
    latency_p: float = 0.0
    latency_min_s: float = 0.0
    latency_max_s: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("dropout_p", "latency_p"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        if not 0.0 <= self.latency_min_s <= self.latency_max_s:
            raise ValueError(
                f"need 0 <= latency_min_s <= latency_max_s, got {self.latency_min_s}, {self.latency_max_s}"
            )

    @property
    def active(self) -> bool:
        return self.dropout_p > 0 or self.latency_p > 0


@dataclass
class FaultStats:
    steps: int = 0  # camera-steps seen
    dropped: int = 0
    delayed: int = 0
    drawn_delays: list[float] = field(default_factory=list)  # as drawn
    served_ages: list[float] = field(default_factory=list)  # how old the served frame really was

    @property
    def delayed_fraction(self) -> float:
        return self.delayed / self.steps if self.steps else 0.0


class FaultyFrameSource:
    """Wraps a FrameSource; implements FrameSource."""

    def __init__(self, source: FrameSource, config: FaultConfig) -> None:
        self.source = source
        self.config = config
        self.rng = np.random.default_rng(config.seed)
        self.stats = FaultStats()
        keep = config.latency_max_s + 0.25
        self._history: dict[str, deque[Frame]] = {c: deque() for c in source.camera_names}
        self._keep = keep

    @property
    def camera_names(self) -> Sequence[str]:
        return self.source.camera_names

    def latest_frames(self) -> list[Frame]:
        cfg = self.config
        frames = self.source.latest_frames()
        out = []
        for f in frames:
            hist = self._history[f.camera]
            if not hist or hist[-1].seq != f.seq or hist[-1].timestamp != f.timestamp:
                hist.append(f)
            while hist and hist[-1].timestamp - hist[0].timestamp > self._keep:
                hist.popleft()
            self.stats.steps += 1
            if cfg.dropout_p and self.rng.random() < cfg.dropout_p:
                self.stats.dropped += 1
                out.append(
                    Frame(camera=f.camera, timestamp=f.timestamp, image=np.zeros_like(f.image), valid=False, seq=f.seq)
                )
                continue
            if cfg.latency_p and self.rng.random() < cfg.latency_p:
                delay = float(self.rng.uniform(cfg.latency_min_s, cfg.latency_max_s))
                self.stats.delayed += 1
                self.stats.drawn_delays.append(delay)
                stale = _newest_at_or_before(hist, f.timestamp - delay)
                self.stats.served_ages.append(f.timestamp - stale.timestamp)
                out.append(stale)
                continue
            out.append(f)
        return out

    def reset(self) -> None:
        for h in self._history.values():
            h.clear()


def _newest_at_or_before(hist: deque[Frame], t: float) -> Frame:
    for f in reversed(hist):
        if f.timestamp <= t + 1e-9:
            return f
    return hist[0]  # not enough history yet: the oldest we have
