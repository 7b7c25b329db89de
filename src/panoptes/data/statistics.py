"""Normalisation statistics of a dataset's train split (contracts.md).

``joints`` and ``action``: per-dimension min/max over the train episodes' manifest entries.
``pose``: per-dimension min/max of the 3 + 6 camera pose over every train step and every chosen camera,
from forward kinematics of the follower joints stored in the sidecars (the joints the policy will see).
Pose stats are shared across cameras, so normalising keeps the cameras' relative geometry; a static
camera (link 0) contributes its fixed pose. Zero ranges stay zero here; the policy's normaliser
handles them.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from panoptes.data.writer import read_manifest
from panoptes.errors import DataError
from panoptes.keys import ACTION, JOINTS, POSE, STATS_KEYS, StatsDict
from panoptes.robot.description import RobotDescription
from panoptes.robot.kinematics import POSE_DIM, CameraKinematics


@dataclass(frozen=True, kw_only=True)
class Range:
    """Per-dimension minimum and maximum of one quantity."""

    min: tuple[float, ...]
    max: tuple[float, ...]

    def __post_init__(self) -> None:
        lo, hi = tuple(float(x) for x in self.min), tuple(float(x) for x in self.max)
        if len(lo) != len(hi) or not lo:
            raise ValueError(f"min and max need the same, non-zero number of values, got {len(lo)} and {len(hi)}")
        if not all(math.isfinite(x) for x in lo + hi) or any(a > b for a, b in zip(lo, hi)):
            raise ValueError(f"statistics must be finite with min <= max, got min={list(lo)} max={list(hi)}")
        object.__setattr__(self, "min", lo)
        object.__setattr__(self, "max", hi)

    def to_dict(self) -> dict[str, list[float]]:
        return {"min": list(self.min), "max": list(self.max)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "range") -> Range:
        if not isinstance(data, Mapping) or set(data) != {"min", "max"}:
            raise ValueError(f"{where} must be a mapping with exactly 'min' and 'max', got {data!r}")
        return cls(min=tuple(data["min"]), max=tuple(data["max"]))


@dataclass(frozen=True, kw_only=True)
class NormalizerStats:
    """What the policy's min-max normaliser is fitted with (contracts.md): ``joints`` and ``action`` (J
    values each), ``pose`` (9, shared across cameras). ``to_dict``/``from_dict`` give the plain layout
    ``{"joints": {"min": [...], "max": [...]}, ...}`` that checkpoints store (weights-only loading)."""

    joints: Range
    action: Range
    pose: Range

    def ranges(self) -> dict[str, Range]:
        return {JOINTS: self.joints, ACTION: self.action, POSE: self.pose}

    def to_dict(self) -> StatsDict:
        return {key: r.to_dict() for key, r in self.ranges().items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NormalizerStats:
        keys = STATS_KEYS
        if not isinstance(data, Mapping) or set(data) != set(keys):
            got = sorted(data) if isinstance(data, Mapping) else type(data).__name__
            raise ValueError(f"normaliser statistics need exactly {list(keys)}, each with 'min' and 'max'; got {got}")
        return cls(**{k: Range.from_dict(data[k], f"stats[{k!r}]") for k in keys})

    @classmethod
    def coerce(cls, stats: NormalizerStats | Mapping[str, Any]) -> NormalizerStats:
        """``stats`` itself, or built from the plain layout (what older code and checkpoints pass)."""
        return stats if isinstance(stats, cls) else cls.from_dict(stats)


def check_robot(manifest: dict[str, Any], robot: RobotDescription, root: str | os.PathLike) -> None:
    """The dataset must have been recorded with this robot description."""
    if manifest.get("description_id") != robot.description_id:
        raise DataError(
            f"dataset {root} was recorded for robot description {manifest.get('description_id')!r}, but the "
            f"experiment's robot {robot.name!r} is {robot.description_id!r}: the geometry differs, so camera poses "
            "would be wrong. Re-record the data, or use the robot description it was recorded with"
        )


def compute_statistics(root: str | os.PathLike, robot: RobotDescription, cameras: Sequence[str]) -> NormalizerStats:
    """Joint, action (J each) and camera-pose (9) ranges over the train split."""
    root = Path(root)
    manifest = read_manifest(root)
    check_robot(manifest, robot, root)
    train = [e for e in manifest["episodes"] if e["split"] == "train"]
    if not train:
        raise DataError(
            f"{root / 'manifest.json'} has no train episodes (splits: "
            f"{ {k: len(v) for k, v in manifest['splits'].items()} }); record more episodes"
        )
    ranges: dict[str, Range] = {}
    for name in (JOINTS, ACTION):
        ranges[name] = Range(
            min=tuple(np.min([e[f"{name}_min"] for e in train], axis=0).tolist()),
            max=tuple(np.max([e[f"{name}_max"] for e in train], axis=0).tolist()),
        )
    kinematics = CameraKinematics(robot, list(cameras))
    lo, hi = np.full(POSE_DIM, np.inf), np.full(POSE_DIM, -np.inf)
    for e in train:
        q = sidecar_joints(root, e, robot.n_joints)
        with torch.no_grad():
            poses = kinematics(torch.from_numpy(q)).reshape(-1, POSE_DIM).numpy()  # (L * N_cam, 9)
        lo, hi = np.minimum(lo, poses.min(0)), np.maximum(hi, poses.max(0))
    return NormalizerStats(**ranges, pose=Range(min=tuple(lo.tolist()), max=tuple(hi.tolist())))


def sidecar_joints(root: Path, entry: dict[str, Any], n_joints: int) -> np.ndarray:
    """(L, J) float64 follower joints of one episode, from its sidecar."""
    path = root / f"{entry['id']}.json"
    try:
        q = np.asarray(json.loads(path.read_text())[JOINTS], dtype=np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"{path}: cannot read the episode's joints ({e}); run validate_dataset({str(root)!r})") from e
    if q.shape != (entry["length"], n_joints):
        raise DataError(f"{path}: joints have shape {q.shape}, the manifest says ({entry['length']}, {n_joints})")
    return q
