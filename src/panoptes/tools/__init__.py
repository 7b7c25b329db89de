"""Developer tools that read the source tree (run as ``python -m panoptes.tools.<name>``)."""
