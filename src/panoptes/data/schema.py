"""The step record (one time step of one episode) and the on-disk sample schema.

Simulator and teleoperation both produce ``StepRecord``s; ``panoptes.data.writer`` is their only
consumer. On disk, one webdataset sample per time step::

    <key>.<camera>.jpg   RGB image, JPEG (one per recorded camera)
    <key>.meta.json      {"episode", "index", "timestamp", "joints", "action",
                          "cam_timestamp": [...], "cam_valid": [...]}   (cameras in manifest order)

The meta fields are ``panoptes.keys.StepMeta`` (names: ``panoptes.keys``).

``key`` is ``<episode_id>_<index:06d>``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from panoptes.interfaces import Frame

SCHEMA_VERSION = 1
META_FIELD = "meta.json"
EPISODE_ID = re.compile(r"^[A-Za-z0-9-]+$")


def image_field(camera: str) -> str:
    return f"{camera}.jpg"


def sample_key(episode_id: str, index: int) -> str:
    return f"{episode_id}_{index:06d}"


@dataclass(frozen=True, kw_only=True, slots=True)
class StepRecord:
    """One recorded time step. ``frames`` holds one Frame per recorded camera, in the writer's camera
    order. ``joints`` are the follower's angles, ``action`` the leader's (or the expert's) target,
    both (J,) model radians."""

    episode_id: str
    index: int
    timestamp: float
    frames: tuple[Frame, ...]
    joints: np.ndarray
    action: np.ndarray

    def __post_init__(self) -> None:
        if not EPISODE_ID.match(self.episode_id):
            raise ValueError(f"episode_id must match {EPISODE_ID.pattern} (it names files), got {self.episode_id!r}")
        if self.index < 0:
            raise ValueError(f"index must be >= 0, got {self.index}")
        j, a = np.asarray(self.joints), np.asarray(self.action)
        if j.ndim != 1 or j.shape != a.shape:
            raise ValueError(f"joints and action must be equal-length vectors, got {j.shape} and {a.shape}")
        if not (np.isfinite(j).all() and np.isfinite(a).all()):
            raise ValueError(f"step {self.episode_id}/{self.index}: joints or action contain NaN/inf")
