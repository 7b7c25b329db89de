"""The simulated twin: the MuJoCo robot and task behind the hardware interfaces, in wall-clock time.
Emulated Protocol 2.0 chains on pseudo-terminals for the follower (driven by the simulation) and
the leader (replaying the task's scripted expert), and cameras rendered into shared memory that
the unchanged capture processes read (camera ``source: twin``)."""

from panoptes_hw.twin.twin import SimTwin, TwinConfig

__all__ = ["SimTwin", "TwinConfig"]
