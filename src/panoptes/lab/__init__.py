"""The lab wing: the pipelines (``make demo``, ``make ablations``), the stages they share, the engines that
run an experiment matrix, and the measurements (``panoptes bench``, the gym's steps per second, the video
tools). No room of the library imports it; the CLI calls into it. See docs/layout.md.
"""
