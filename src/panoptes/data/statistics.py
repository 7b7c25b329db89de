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
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from panoptes.data.writer import read_manifest
from panoptes.errors import DataError
from panoptes.robot.description import RobotDescription
from panoptes.robot.kinematics import POSE_DIM, CameraKinematics


def check_robot(manifest: dict[str, Any], robot: RobotDescription, root: str | os.PathLike) -> None:
    """The dataset must have been recorded with this robot description."""
    if manifest.get("description_id") != robot.description_id:
        raise DataError(
            f"dataset {root} was recorded for robot description {manifest.get('description_id')!r}, but the "
            f"experiment's robot {robot.name!r} is {robot.description_id!r}: the geometry differs, so camera poses "
            "would be wrong. Re-record the data, or use the robot description it was recorded with"
        )


def compute_statistics(
    root: str | os.PathLike, robot: RobotDescription, cameras: Sequence[str]
) -> dict[str, dict[str, list[float]]]:
    """``{"joints": {"min": [J], "max": [J]}, "action": {...}, "pose": {"min": [9], "max": [9]}}`` (train split)."""
    root = Path(root)
    manifest = read_manifest(root)
    check_robot(manifest, robot, root)
    train = [e for e in manifest["episodes"] if e["split"] == "train"]
    if not train:
        raise DataError(
            f"{root / 'manifest.json'} has no train episodes (splits: "
            f"{ {k: len(v) for k, v in manifest['splits'].items()} }); record more episodes"
        )
    stats: dict[str, dict[str, list[float]]] = {}
    for name in ("joints", "action"):
        stats[name] = {
            "min": np.min([e[f"{name}_min"] for e in train], axis=0).tolist(),
            "max": np.max([e[f"{name}_max"] for e in train], axis=0).tolist(),
        }
    kinematics = CameraKinematics(robot, list(cameras))
    lo, hi = np.full(POSE_DIM, np.inf), np.full(POSE_DIM, -np.inf)
    for e in train:
        q = sidecar_joints(root, e, robot.n_joints)
        with torch.no_grad():
            poses = kinematics(torch.from_numpy(q)).reshape(-1, POSE_DIM).numpy()  # (L * N_cam, 9)
        lo, hi = np.minimum(lo, poses.min(0)), np.maximum(hi, poses.max(0))
    stats["pose"] = {"min": lo.tolist(), "max": hi.tolist()}
    return stats


def sidecar_joints(root: Path, entry: dict[str, Any], n_joints: int) -> np.ndarray:
    """(L, J) float64 follower joints of one episode, from its sidecar."""
    path = root / f"{entry['id']}.json"
    try:
        q = np.asarray(json.loads(path.read_text())["joints"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"{path}: cannot read the episode's joints ({e}); run validate_dataset({str(root)!r})") from e
    if q.shape != (entry["length"], n_joints):
        raise DataError(f"{path}: joints have shape {q.shape}, the manifest says ({entry['length']}, {n_joints})")
    return q
