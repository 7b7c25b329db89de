"""The policy runtime: typed records and the source/sink protocols robots implement."""

from panoptes.runtime.interfaces import Clock, Frame, FrameSource, JointSink, JointSource, JointState

__all__ = ["Clock", "Frame", "FrameSource", "JointSink", "JointSource", "JointState"]
