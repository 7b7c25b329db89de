"""A small checkpoint and a real ``panoptes serve`` process on the loopback, for the server's tests."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

NECK = ["head_front", "head_back", "head_left", "head_right"]  # the `neck` variant's cameras
TOKEN = "a-test-token"


def tiny_checkpoint(path: Path) -> Path:
    """A random-init whole-body policy on the neck cameras (tiny CNN, one decoder layer, 2 DDIM steps)."""
    import torch

    from panoptes.bench.workloads import stand_in_stats
    from panoptes.config import experiment_from_dict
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


@contextmanager
def serve_process(checkpoint: Path, token_file: Path, *extra: str, timeout_s: float = 180.0):
    """``panoptes serve`` on a free loopback port: yields (process, address, its stderr lines so far)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "panoptes.cli.main", "serve", "--checkpoint", str(checkpoint), "--port", "0",
         "--token-file", str(token_file), "--threads", "1", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    errors: list[str] = []
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    threading.Thread(target=lambda: errors.extend(proc.stderr), daemon=True).start()
    try:
        try:
            first = lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"panoptes serve printed no address in {timeout_s} s: {''.join(errors)}") from None
        yield proc, json.loads(first)["address"], errors
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
