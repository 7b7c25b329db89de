"""What a simulated task is: it adds objects to a scene, randomises them from a seed, and scores
the state the way the paper scores the real robot.

Task modules import no MuJoCo at import time (the catalogue imports them to register the names);
they receive the model and data from the environment.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from typing import Any, ClassVar

import numpy as np

from panoptes.errors import ConfigError
from panoptes.sim.scene import SceneBuilder


class Palette(StrEnum):
    TRAIN = "train"  # the colours demonstrations see
    UNSEEN = "unseen"  # the paper's T2 "unseen object appearance": colours never used in training


class ShapeSet(StrEnum):
    TRAIN = "train"
    UNSEEN = "unseen"  # the paper's T3 "unseen objects": shapes never used in training


# Warm, saturated colours for training; cool/pastel/dark ones for evaluation, so the two never overlap.
TRAIN_COLOURS = ((0.85, 0.15, 0.12), (0.95, 0.55, 0.05), (0.95, 0.85, 0.10), (0.20, 0.65, 0.25))
UNSEEN_COLOURS = ((0.55, 0.25, 0.75), (0.10, 0.75, 0.80), (0.95, 0.55, 0.75), (0.25, 0.25, 0.28))


def palette_colours(palette: Palette) -> tuple[tuple[float, float, float], ...]:
    return TRAIN_COLOURS if Palette(palette) is Palette.TRAIN else UNSEEN_COLOURS


@dataclass(frozen=True, kw_only=True)
class TaskScore:
    """``score`` in [0, 1] is the paper's metric (a fraction for sweeping, 0/1 otherwise);
    ``success`` is whether the episode counts as solved."""

    score: float
    success: bool
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class TaskOptions:
    """Options every task has; subclasses add their own fields."""

    episode_seconds: float = 30.0
    palette: Palette = Palette.TRAIN
    shapes: ShapeSet = ShapeSet.TRAIN

    def __post_init__(self) -> None:
        object.__setattr__(self, "palette", Palette(self.palette))
        object.__setattr__(self, "shapes", ShapeSet(self.shapes))
        if self.episode_seconds <= 0:
            raise ValueError(f"episode_seconds must be > 0, got {self.episode_seconds}")


class SimTask(ABC):
    """One task instance with fixed options. ``build`` once per scene, ``reset`` per episode."""

    name: ClassVar[str]
    paper_row: ClassVar[str]
    options_type: ClassVar[type[TaskOptions]] = TaskOptions

    def __init__(self, options: TaskOptions | None = None) -> None:
        self.options = options or self.options_type()
        if not isinstance(self.options, self.options_type):
            raise TypeError(
                f"{type(self).__name__} takes {self.options_type.__name__}, got {type(self.options).__name__}"
            )

    @property
    def episode_seconds(self) -> float:
        return self.options.episode_seconds

    @abstractmethod
    def build(self, scene: SceneBuilder) -> None:
        """Add the task's bodies and materials."""

    @abstractmethod
    def reset(self, model, data, rng: np.random.Generator) -> None:
        """Place the objects for a new episode (the robot is already at home, data reset)."""

    @abstractmethod
    def score(self, model, data) -> TaskScore:
        """The paper's metric on the current state."""


@dataclass(frozen=True, kw_only=True)
class TaskEntry:
    """What ``panoptes.catalogue.tasks`` holds: a task class and the options of a named variant."""

    name: str
    task_class: type[SimTask]
    options: TaskOptions
    description: str

    def make(self, **overrides: Any) -> SimTask:
        known = [f.name for f in fields(self.options)]
        unknown = sorted(set(overrides) - set(known))
        if unknown:
            raise ConfigError(f"task {self.name!r} has no option(s) {unknown}; its options are {known}")
        try:
            opts = replace(self.options, **overrides) if overrides else self.options
        except (TypeError, ValueError) as e:  # a value the options' own checks refuse
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"task {self.name!r}: {e}") from None
        return self.task_class(opts)


# ---- helpers tasks share ---------------------------------------------------------------------------


def free_body_qpos_address(model, body_name: str) -> int:
    """qpos index of a body's free joint (7 numbers: position, quaternion)."""
    from panoptes.sim.backend import import_mujoco

    mj = import_mujoco()
    bid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, body_name)
    if bid < 0:
        raise KeyError(f"the scene has no body {body_name!r}")
    jid = model.body_jntadr[bid]
    if jid < 0 or model.jnt_type[jid] != mj.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body_name!r} has no free joint")
    return int(model.jnt_qposadr[jid])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def upright_cos(data, body_id: int) -> float:
    """Cosine between a body's z axis and the world's (1 = upright)."""
    return float(data.xmat[body_id].reshape(3, 3)[2, 2])
