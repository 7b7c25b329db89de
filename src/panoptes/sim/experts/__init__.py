"""Scripted experts: privileged-state demonstrators, registered in ``panoptes.catalogue.experts`` under
the name of the task they demonstrate. Experts import their tasks; tasks never import experts."""

from __future__ import annotations

import numpy as np

from panoptes.catalogue import experts
from panoptes.sim.experts.base import ScriptedExpert, Segment
from panoptes.sim.experts.stow import StowExpert
from panoptes.sim.experts.sweep import SweepExpert
from panoptes.sim.experts.unbox import UnboxExpert

__all__ = ["ScriptedExpert", "Segment", "make_expert"]

experts.add("sweep", SweepExpert)
experts.add("unbox", UnboxExpert)
experts.add("stow", StowExpert)


def make_expert(task, rng: np.random.Generator) -> ScriptedExpert:
    """The registered expert for ``task`` (looked up by ``task.name``), seeded by ``rng``."""
    if task.name not in experts:
        known = ", ".join(experts.names()) or "(none)"
        raise LookupError(
            f"no scripted expert is registered for task {task.name!r} ({type(task).__name__}); experts exist "
            f"for: {known}. Register one with panoptes.catalogue.experts.add({task.name!r}, factory) or "
            f"through the entry-point group '{experts.entry_point_group}'."
        )
    return experts.get(task.name)(task, rng)
