"""Writing and loading the checkpoints of a trained policy.

Checkpoints are Lightning ``.ckpt`` files whose ``state_dict`` holds the EMA weights (the deployed ones)
and whose ``panoptes`` entry holds the resolved config, the normaliser statistics, the robot
description id and the camera list. They load with ``weights_only=True``: no pickled code runs.

**The frozen encoder is not copied into the checkpoint** (format 2). A frozen encoder built from a
weights file (CLIP, DINO, the packaged EfficientNet-Lite0, any file given as ``encoder.weights``) is
stored as its identity, ``{"name", "file", "sha256", "bytes"}``; ``load_policy`` rebuilds it from the
file and refuses, naming both hashes and the file, when the file is missing or differs. An encoder
without a file (``random`` init, or trained from scratch) and an encoder that trains are stored whole,
as before: there the checkpoint is the only copy of the weights. Format-1 checkpoints (encoder inside)
still load.

``finish_checkpoint`` is the one place that decides what a checkpoint holds: the Lightning system
calls it from ``on_save_checkpoint``, and ``save_checkpoint`` (for writers outside training, such as
importers) calls it too.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from panoptes.config import ExperimentConfig, experiment_from_dict
from panoptes.data.statistics import NormalizerStats
from panoptes.errors import MissingFileError, UserError, torch_file_problem
from panoptes.robot.description import RobotDescription
from panoptes.robot.registry import get_robot

CHECKPOINT_KEY = "panoptes"
FORMAT = 2  # 1: the frozen encoder's tensors inside; 2: its identity instead (when it has a weights file)
ENCODER_PREFIX = "policy.encoder."  # the encoder's keys in a checkpoint's state dicts
STATE_DICTS = ("state_dict", "current_model_state")  # the deployed (EMA) weights, and the raw ones beside them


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
    with open(path, "rb") as f:
        head = f.read(4)
    if head != ZIP_MAGIC:  # empty, text, another format: not worth unpickling
        raise not_a_checkpoint(path, torch_file_problem(path, None))
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated archive, or pickled objects that weights_only refuses
        raise not_a_checkpoint(path, torch_file_problem(path, e)) from None
    if not isinstance(ckpt, dict) or CHECKPOINT_KEY not in ckpt:
        raise not_a_checkpoint(path, f"a torch file without the '{CHECKPOINT_KEY}' entry")
    return ckpt


def check_fits(module: torch.nn.Module, state: dict, path: str | Path) -> None:
    """Refuse weights whose layers do not fit ``module``, naming the layer and both shapes."""
    from panoptes.encoders.base import state_misfit

    why = state_misfit(module, state)
    if why:
        raise CheckpointError(
            f"the weights in {path} do not fit the model its settings build: {why}",
            hint="load it with the model settings it was trained with (policy.*, encoder.*, observation.*), "
            "or train a new run",
        )


def load_policy(
    path: str | Path, map_location: str | torch.device = "cpu", robot: RobotDescription | None = None
) -> LoadedPolicy:
    """Rebuild the policy with its EMA weights, in eval mode. ``robot`` is the robot it will drive;
    a different camera layout or geometry raises instead of silently mis-pairing cameras."""
    from panoptes.policy.archs import build_policy

    ckpt = read_checkpoint(path)
    meta = ckpt[CHECKPOINT_KEY]
    cfg = experiment_from_dict(meta["config"])
    robot = robot or get_robot(cfg.robot)  # the name it was trained with, or its layout file
    if robot.description_id != meta["description_id"]:
        raise CheckpointError(
            f"{path} was trained for robot {meta['description_id']}, but this robot is {robot.description_id}; "
            "its joints or camera layout differ. Retrain, or load it with the robot description it was trained on."
        )
    missing = [c for c in meta["cameras"] if c not in robot.camera_names]
    if missing:
        raise CheckpointError(f"{path} needs cameras {missing}, which robot {robot.name} does not have")
    identity = meta.get("encoder")
    if identity is None:  # every weight is in the checkpoint: do not look for pretrained encoder files
        cfg.encoder.weights = "random"
    elif cfg.encoder.weights is not None:  # an explicit file: the one training resolved (absolute)
        cfg.encoder.weights = identity["file"]
    # (weights null: resolved again here, through the encoder's environment variable or packaged file)
    try:
        policy = build_policy(cfg, robot, meta["stats"])
    except FileNotFoundError as e:
        if identity is None:
            raise
        raise CheckpointError(encoder_refusal(path, identity, f"its weights file is missing ({e})")) from e
    if identity is not None:
        check_encoder_file(path, identity, policy.encoder.weights_file)
    if list(policy.camera_names) != list(meta["cameras"]):
        raise CheckpointError(f"camera order {policy.camera_names} differs from the checkpoint's {meta['cameras']}")
    state = {k.removeprefix("policy."): v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    if identity is not None:  # the frozen encoder comes from its file, checked above
        state |= {k: v for k, v in policy.state_dict().items() if k.startswith("encoder.")}
    check_fits(policy, state, path)
    policy.load_state_dict(state, strict=True)
    policy.to(map_location).eval()
    return LoadedPolicy(policy=policy, cfg=cfg, robot=robot, path=Path(path))


# ---- writing --------------------------------------------------------------------------------------------


def checkpoint_metadata(cfg: ExperimentConfig, robot: RobotDescription, policy: torch.nn.Module, stats) -> dict:
    """Everything needed to rebuild the policy and refuse a mismatched robot or encoder file; plain
    types only, so the checkpoint loads with ``torch.load(weights_only=True)``."""
    return {
        "format": FORMAT,
        "config": cfg.to_dict(),
        "robot": robot.name,
        "description_id": robot.description_id,
        "cameras": list(policy.camera_names),
        "n_joints": robot.n_joints,
        "stats": None if stats is None else NormalizerStats.coerce(stats).to_dict(),  # the plain layout
        "encoder": encoder_identity(policy.encoder),
    }


def finish_checkpoint(
    checkpoint: dict[str, Any], cfg: ExperimentConfig, robot: RobotDescription, policy: torch.nn.Module, stats
) -> dict[str, Any]:
    """Make ``checkpoint`` (a dict with ``state_dict``: ``policy.``-prefixed keys, and optionally
    ``current_model_state``) a panoptes checkpoint: add the metadata, and leave the frozen encoder's
    tensors out of every state dict when it is stored by identity. Returns the same dict."""
    meta = checkpoint_metadata(cfg, robot, policy, stats)
    checkpoint[CHECKPOINT_KEY] = meta
    if meta["encoder"] is not None:
        for key in STATE_DICTS:
            if key in checkpoint:
                checkpoint[key] = {k: v for k, v in checkpoint[key].items() if not k.startswith(ENCODER_PREFIX)}
    return checkpoint


def save_checkpoint(
    path: str | Path, *, cfg: ExperimentConfig, robot: RobotDescription, policy: torch.nn.Module, stats
) -> Path:
    """Write ``policy`` (a ``WholeBodyPolicy``; its current weights are the deployed ones) as a
    checkpoint ``load_policy`` reads, without a Lightning trainer. ``stats``: the normaliser statistics."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"policy." + k: v.detach().cpu() for k, v in policy.state_dict().items()}
    torch.save(finish_checkpoint({"state_dict": state}, cfg, robot, policy, stats), path)
    return path


def restore_frozen_encoder(checkpoint: dict[str, Any], policy: torch.nn.Module) -> None:
    """Before a checkpoint is loaded into a live system (resuming training): put the frozen encoder's
    tensors, which the checkpoint holds by identity only, back into its state dicts from ``policy``
    (built from the same file, which is checked)."""
    identity = checkpoint.get(CHECKPOINT_KEY, {}).get("encoder")
    if identity is None:
        return
    check_encoder_file("the checkpoint being resumed", identity, policy.encoder.weights_file)
    frozen = {"policy." + k: v for k, v in policy.state_dict().items() if k.startswith("encoder.")}
    for key in STATE_DICTS:
        if key in checkpoint:
            checkpoint[key] = checkpoint[key] | frozen


# ---- the frozen encoder's identity ----------------------------------------------------------------------


def encoder_identity(encoder: torch.nn.Module) -> dict[str, Any] | None:
    """``{"name", "file", "sha256", "bytes"}`` for a frozen encoder built from a weights file (it is
    left out of checkpoints); ``None`` when the checkpoint must carry the encoder's tensors (it trains,
    or it has no file: random init or trained from scratch)."""
    if not encoder.frozen or encoder.weights_file is None:
        return None
    file = Path(encoder.weights_file).resolve()
    return {"name": encoder.name, "file": str(file), "sha256": file_sha256(file), "bytes": file.stat().st_size}


_HASHES: dict[tuple[str, int, int], str] = {}  # (file, size, mtime_ns) -> sha256: checkpoints are saved often


def file_sha256(path: Path) -> str:
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        digest = hashlib.sha256()
        with path.open("rb") as f:
            while chunk := f.read(1 << 22):
                digest.update(chunk)
        _HASHES[key] = digest.hexdigest()
    return _HASHES[key]


def check_encoder_file(source: str | Path, identity: dict[str, Any], weights_file: Path | None) -> None:
    """Refuse an encoder whose weights file is not the one the checkpoint was trained with."""
    if weights_file is None:
        raise CheckpointError(encoder_refusal(source, identity, "this encoder was built without a weights file"))
    found = file_sha256(Path(weights_file).resolve())
    if found != identity["sha256"]:
        raise CheckpointError(
            encoder_refusal(source, identity, f"the file {weights_file} has sha256 {found}, a different file")
        )


def encoder_refusal(source: str | Path, identity: dict[str, Any], why: str) -> str:
    return (
        f"{source} holds frozen encoder {identity['name']!r} by identity only: its weights file "
        f"{identity['file']} ({identity['bytes']} bytes) with sha256 {identity['sha256']}. Refusing to load, "
        f"because {why}. Put that exact file at {identity['file']} (or, if the experiment's encoder.weights "
        "is null, where its environment variable or package points) and load again."
    )
