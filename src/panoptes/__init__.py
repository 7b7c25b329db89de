"""panoptes: whole-body visuomotor robot learning (RoboPanoptes)."""

__version__ = "0.1.0"

from panoptes import threads as _threads

_threads.quiet_openmp()  # before anything imports torch: OpenMP reads its wait policy when loaded
