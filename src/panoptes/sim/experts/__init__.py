"""Scripted experts: privileged-state demonstrators, one per task (see each task's ``make_expert``)."""

from panoptes.sim.experts.base import ScriptedExpert, Segment

__all__ = ["ScriptedExpert", "Segment"]
