"""The simulated tasks, registered in ``panoptes.catalogue.tasks`` (importing this touches no MuJoCo).

Each entry is a ``TaskEntry``: a task class and the options of one named variant. ``get_task(name,
**overrides)`` builds an instance, e.g. ``get_task("sweep", n_blocks=8)``.
"""

from __future__ import annotations

from typing import Any

from panoptes.catalogue import tasks
from panoptes.sim.tasks.base import Palette, ShapeSet, SimTask, TaskEntry, TaskOptions, TaskScore
from panoptes.sim.tasks.stow import StowOptions, StowTask
from panoptes.sim.tasks.sweep import SweepOptions, SweepTask
from panoptes.sim.tasks.unbox import UnboxOptions, UnboxTask

__all__ = ["Palette", "ShapeSet", "SimTask", "TaskEntry", "TaskOptions", "TaskScore", "get_task"]


def _entry(name: str, cls: type[SimTask], options: TaskOptions, description: str) -> None:
    tasks.add(name, TaskEntry(name=name, task_class=cls, options=options, description=description))


_entry("sweep", SweepTask, SweepOptions(), "24 blocks in a ring, 4 under a low shelf, into the 20x20 cm zone (paper)")
_entry(
    "sweep-large",
    SweepTask,
    SweepOptions(n_blocks=0, n_large=1, shelf=False, episode_seconds=30.0),
    "one large object into the zone, still upright (paper's large-object variant)",
)
_entry(
    "sweep-mixed",
    SweepTask,
    SweepOptions(n_blocks=12, n_large=1, n_under_shelf=2),
    "12 blocks, 2 under the shelf, and one large object",
)
_entry(
    "sweep-easy",
    SweepTask,
    SweepOptions(n_blocks=8, shelf=False, ring=(0.16, 0.26), episode_seconds=25.0),
    "the demo's variant: 8 blocks in a near ring, no shelf (small datasets suffice)",
)
_entry("unbox", UnboxTask, UnboxOptions(), "open a lidded box with a hole in its side (paper); success: lid off")
_entry("stow", StowTask, StowOptions(), "push two objects into an open drawer and close it (simplified, see its docs)")


def get_task(name: str, **overrides: Any) -> SimTask:
    entry: TaskEntry = tasks.get(name)
    return entry.make(**overrides)
