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
from panoptes.errors import MissingFileError, UserError
from panoptes.robot.description import RobotDescription
from panoptes.robot.registry import get_robot
from panoptes.training.system import CHECKPOINT_KEY


class CheckpointError(UserError, ValueError):
    """A file that is not a panoptes checkpoint, or one that does not fit the robot it should drive."""


@dataclass(kw_only=True)
class LoadedPolicy:
    policy: torch.nn.Module
    cfg: ExperimentConfig
    robot: RobotDescription
    path: Path


ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive


def not_a_checkpoint(path: Path, why: str) -> CheckpointError:
    return CheckpointError(
        f"not a panoptes checkpoint: {path} ({why})",
        hint="give a .ckpt that `panoptes train` wrote (it prints the path), e.g. runs/<experiment>/<run>/checkpoints/last.ckpt",
    )


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint's dict, loaded with ``weights_only=True``. Every way a file can fail to be one
    (missing, a folder, empty, text or YAML, truncated, another program's pickle) raises one error
    that names the file and why."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"checkpoint {path} does not exist (train one with `panoptes train`)")
    if path.is_dir():
        raise not_a_checkpoint(path, "a folder; checkpoints are the .ckpt files in its checkpoints/ folder")
    size = path.stat().st_size
    if size == 0:
        raise not_a_checkpoint(path, "the file is empty")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != ZIP_MAGIC:
        kind = "a text file" if all(32 <= b < 127 or b in (9, 10, 13) for b in head) else "not a torch zip archive"
        raise not_a_checkpoint(path, f"{kind}, {size} bytes")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated archive, or pickled objects that weights_only refuses
        why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "central directory" in why or "failed finding" in why or isinstance(e, (EOFError, OSError)):
            why = f"truncated or damaged, {size} bytes"
        raise not_a_checkpoint(path, why[:200]) from None
    if not isinstance(ckpt, dict) or CHECKPOINT_KEY not in ckpt:
        raise not_a_checkpoint(path, f"a torch file without the '{CHECKPOINT_KEY}' entry")
    return ckpt


def load_policy(
    path: str | Path, map_location: str | torch.device = "cpu", robot: RobotDescription | None = None
) -> LoadedPolicy:
    """Rebuild the policy with its EMA weights, in eval mode. ``robot`` is the robot it will drive;
    a different camera layout or geometry raises instead of silently mis-pairing cameras."""
    from panoptes.policy.model import WholeBodyPolicy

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
    policy = WholeBodyPolicy(cfg, robot, meta["stats"])
    if list(policy.camera_names) != list(meta["cameras"]):
        raise CheckpointError(f"camera order {policy.camera_names} differs from the checkpoint's {meta['cameras']}")
    state = {k.removeprefix("policy."): v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    policy.load_state_dict(state, strict=True)
    policy.to(map_location).eval()
    return LoadedPolicy(policy=policy, cfg=cfg, robot=robot, path=Path(path))
