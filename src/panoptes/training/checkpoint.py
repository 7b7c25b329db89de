"""Loading a trained policy for evaluation and deployment.

Checkpoints are Lightning ``.ckpt`` files whose ``state_dict`` holds the EMA weights (the deployed ones)
and whose ``panoptes`` entry holds the resolved config, the normaliser statistics, the robot
description id and the camera list. They load with ``weights_only=True``: no pickled code runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from panoptes.config import ExperimentConfig, experiment_from_dict
from panoptes.robot.description import RobotDescription
from panoptes.robot.registry import get_robot
from panoptes.training.system import CHECKPOINT_KEY


class CheckpointError(ValueError):
    pass


@dataclass(kw_only=True)
class LoadedPolicy:
    policy: torch.nn.Module
    cfg: ExperimentConfig
    robot: RobotDescription
    path: Path


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist (train one with `panoptes train`)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if CHECKPOINT_KEY not in ckpt:
        raise CheckpointError(f"{path} is not a panoptes checkpoint (no '{CHECKPOINT_KEY}' entry)")
    return ckpt


def load_policy(
    path: str | Path, map_location: str | torch.device = "cpu", robot: RobotDescription | None = None
) -> LoadedPolicy:
    """Rebuild the policy with its EMA weights, in eval mode. ``robot`` is the robot it will drive;
    a different camera layout or geometry raises instead of silently mis-pairing cameras."""
    from panoptes.policy.archs import build_policy

    ckpt = read_checkpoint(path)
    meta = ckpt[CHECKPOINT_KEY]
    cfg = experiment_from_dict(meta["config"])
    robot = robot or get_robot(meta["robot"])
    if robot.description_id != meta["description_id"]:
        raise CheckpointError(
            f"{path} was trained for robot {meta['description_id']}, but this robot is {robot.description_id}; "
            "its joints or camera layout differ. Retrain, or load it with the robot description it was trained on."
        )
    missing = [c for c in meta["cameras"] if c not in robot.camera_names]
    if missing:
        raise CheckpointError(f"{path} needs cameras {missing}, which robot {robot.name} does not have")
    # The weights come from the checkpoint: do not look for pretrained encoder files.
    cfg.encoder.weights = "random"
    policy = build_policy(cfg, robot, meta["stats"])
    if list(policy.camera_names) != list(meta["cameras"]):
        raise CheckpointError(f"camera order {policy.camera_names} differs from the checkpoint's {meta['cameras']}")
    state = {k.removeprefix("policy."): v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    policy.load_state_dict(state, strict=True)
    policy.to(map_location).eval()
    return LoadedPolicy(policy=policy, cfg=cfg, robot=robot, path=Path(path))
