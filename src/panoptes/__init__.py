"""panoptes: whole-body visuomotor robot learning (RoboPanoptes)."""

__version__ = "0.1.0"
