"""A small checkpoint and a real ``panoptes serve`` process on the loopback, for the server's tests."""

from __future__ import annotations

from pathlib import Path

NECK = ["head_front", "head_back", "head_left", "head_right"]  # the `neck` variant's cameras
TOKEN = "a-test-token"


def tiny_checkpoint(path: Path) -> Path:
    """A random-init whole-body policy on the neck cameras (tiny CNN, one decoder layer, 2 DDIM steps)."""
    import torch

    from panoptes.config import experiment_from_dict
    from panoptes.lab.bench.workloads import stand_in_stats
    from panoptes.policy.model import WholeBodyPolicy
    from panoptes.robot import get_robot
    from panoptes.training.checkpoint import save_checkpoint

    robot = get_robot("robopanoptes")
    cfg = experiment_from_dict({
        "name": "tiny-served", "encoder": {"name": "tiny-cnn", "weights": "random"},
        "observation": {"variant": "neck"},
        "policy": {"n_layers": 1, "d_model": 32, "n_heads": 2, "d_ff": 64, "image_dim": 16, "dropout": 0.0},
        "diffusion": {"inference_steps": 2},
    })  # fmt: skip
    torch.manual_seed(0)
    stats = stand_in_stats(robot)
    policy = WholeBodyPolicy(cfg, robot, stats).eval()
    return save_checkpoint(path, cfg=cfg, robot=robot, policy=policy, stats=stats)


def serve_process(checkpoint: Path, token_file: Path, *extra: str):
    """``panoptes serve`` on a free loopback port (one torch thread): (process, address, stderr lines)."""
    from panoptes.serve.server import server_process

    return server_process(checkpoint, token_file, "--threads", "1", *extra)
