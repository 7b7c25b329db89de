"""What a panoptes Gymnasium environment is made of: a task, a scenario, cameras, a render size and an
episode length, checked when the environment is made.

Every choice is one ``panoptes sim eval`` takes too (``--task``, ``--scenario``, ``--size``,
``--set episode_seconds=...``; the cameras are the policy's), so a run of the environment can be
repeated with the command and the other way round.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from panoptes.errors import ConfigError
from panoptes.robot.description import RobotDescription

BLINK_MODES = ("mask", "black")
MAX_SIDE = 4096  # the offscreen buffer's limit (sim.render)


@dataclass(frozen=True, kw_only=True)
class GymConfig:
    task: str = "sweep"  # a registered task (`panoptes list`)
    scenario: str = "nominal"  # camera faults, task changes, robot appearance (sim.scenarios)
    width: int = 96
    height: int = 96
    cameras: str | tuple[str, ...] = "whole-body"  # an observation variant's name, or camera names
    top_down: bool = False  # add the external top-down camera to the observed cameras
    episode_seconds: float | None = None  # default: the task's own time limit
    task_options: dict[str, Any] = field(default_factory=dict)  # other task options (sim eval's --set)
    blink_mode: str = "mask"  # how a failed camera reaches the agent: mask (camera_valid=0) or black
    max_frame_age_s: float = 1.0  # a frame older than this counts as failed (runtime.observer)
    robot: str = "robopanoptes"

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= MAX_SIDE:
                raise ConfigError(f"{name} must be a whole number of pixels in [8, {MAX_SIDE}], got {v!r}")
        if not isinstance(self.cameras, str):
            object.__setattr__(self, "cameras", tuple(self.cameras))
            if not self.cameras:
                raise ConfigError("cameras is empty: name an observation variant (e.g. 'whole-body') or cameras")
        if self.episode_seconds is not None and not self.episode_seconds > 0:
            raise ConfigError(f"episode_seconds must be > 0 (simulated seconds), got {self.episode_seconds!r}")
        if "episode_seconds" in self.task_options:
            raise ConfigError("give the episode length as episode_seconds=..., not inside task_options")
        if self.blink_mode not in BLINK_MODES:
            raise ConfigError(f"blink_mode must be one of {', '.join(BLINK_MODES)}, got {self.blink_mode!r}")
        if not self.max_frame_age_s > 0:
            raise ConfigError(f"max_frame_age_s must be > 0 seconds, got {self.max_frame_age_s!r}")
        self._check_names()

    def _check_names(self) -> None:
        """Unknown task, scenario or option names fail here, each with the known ones."""
        from panoptes.catalogue import tasks
        from panoptes.sim.scenarios import get_scenario

        entry = tasks.get(self.task)  # raises with the known task names
        get_scenario(self.scenario)  # raises with the known scenario names
        known = {f.name for f in dataclasses.fields(entry.options)}
        unknown = sorted(set(self.task_options) - known)
        if unknown:
            raise ConfigError(
                f"task {self.task!r} has no option(s) {unknown}; its options are: {', '.join(sorted(known))}"
            )

    @property
    def task_overrides(self) -> dict[str, Any]:
        """What sim eval's ``task_overrides`` would hold for the same choice."""
        length = {} if self.episode_seconds is None else {"episode_seconds": float(self.episode_seconds)}
        return {**self.task_options, **length}

    def cameras_for(self, robot: RobotDescription) -> tuple[str, ...]:
        """The observed cameras in observation order: the variant's (or the named ones), then the
        external top-down camera when ``top_down`` is set and it is not among them."""
        if isinstance(self.cameras, str):
            from panoptes.observations import get_variant

            names = get_variant(self.cameras).cameras_for(robot)  # raises with the known variants
        else:
            names = self.cameras
        for name in names:
            if name not in robot.camera_names:
                raise ConfigError(
                    f"robot {robot.name!r} has no camera {name!r}; cameras: {', '.join(robot.camera_names)}"
                )
        if len(set(names)) != len(names):
            raise ConfigError(f"cameras must not repeat, got {list(names)}")
        if self.top_down:
            external = [c.name for c in robot.external_cameras]
            if not external:
                raise ConfigError(f"robot {robot.name!r} has no external camera for top_down=True")
            if external[0] not in names:
                names = (*names, external[0])
        return tuple(names)
