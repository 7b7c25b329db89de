"""Where the policy runtime meets a robot: the simulator and the real robot both implement these.

Observations cross the boundary as small typed records; the rollout loop, the fault injector and
the observation assembler are written once against these protocols.

The module sits at the bottom of the house (it imports only numpy): data records frames, the simulator
and the hardware drivers produce them, the runtime consumes them, and none of those should have to
import the runtime to name a ``Frame``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, kw_only=True, slots=True)
class Frame:
    """One camera image. ``image`` is RGB uint8 (H, W, 3). ``timestamp`` is the capture time in
    seconds on the source's monotonic clock. ``valid`` is False when the read failed, the frame is
    too old, or the capture process died; the image is then not to be trusted."""

    camera: str
    timestamp: float
    image: np.ndarray
    valid: bool = True
    seq: int = -1  # the source's frame counter, -1 if it keeps none


@dataclass(frozen=True, kw_only=True, slots=True)
class JointState:
    """Joint angles in model radians (J,), with the time they were read."""

    timestamp: float
    position: np.ndarray
    velocity: np.ndarray | None = None
    current: np.ndarray | None = None


@runtime_checkable
class FrameSource(Protocol):
    @property
    def camera_names(self) -> Sequence[str]: ...

    def latest_frames(self) -> list[Frame]:
        """The newest frame of every camera, in ``camera_names`` order."""
        ...


@runtime_checkable
class JointSource(Protocol):
    def read_joints(self) -> JointState: ...


@runtime_checkable
class JointSink(Protocol):
    def command_joints(self, target: np.ndarray) -> None:
        """Send joint targets (J,), model radians. Implementations clamp to their joint limits."""
        ...


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...
