"""Building what the benchmarks measure: an experiment's policy with stand-in statistics, observation
streams, and which published figures and targets apply to a configuration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from panoptes.config import ExperimentConfig, load_experiment
from panoptes.keys import ACTION, CAMERA_VALID, IMAGES, JOINTS, POSE, RuntimeObservation, StatsDict
from panoptes.robot.description import RobotDescription


def bench_config(
    experiment: str, overrides: list[str] | None = None, weights: str | None = "random"
) -> ExperimentConfig:
    """The experiment with ``encoder.weights`` (``random`` unless asked otherwise: speed does not depend
    on the values, and the paper's CLIP file is not on every machine)."""
    cfg = load_experiment(experiment, list(overrides or []))
    if weights is not None:
        cfg.encoder.weights = weights
    cfg.tracking.enabled = False
    return cfg


def stand_in_stats(robot: RobotDescription) -> StatsDict:
    """Normaliser statistics from the joint limits (the values do not change any timing)."""
    lo, hi = robot.joint_limits[:, 0].tolist(), robot.joint_limits[:, 1].tolist()
    return {
        JOINTS: {"min": lo, "max": hi},
        ACTION: {"min": lo, "max": hi},
        POSE: {"min": [-0.6, -0.6, -0.1, -1, -1, -1, -1, -1, -1], "max": [0.6, 0.6, 0.6, 1, 1, 1, 1, 1, 1]},
    }


def build_policy(cfg: ExperimentConfig, seed: int = 0):
    import torch

    from panoptes.policy.model import WholeBodyPolicy
    from panoptes.robot.registry import get_robot

    robot = get_robot(cfg.robot)
    torch.manual_seed(seed)
    return WholeBodyPolicy(cfg, robot, stand_in_stats(robot)).eval(), robot


class ObservationStream:
    """What a runner hands the policy at successive observation ticks: T_o steps sliding by one, random
    frames (B, N, H, W, 3) and joints per step; ``obs(k)`` is the window ending at step k (k >= 0;
    earlier steps repeat step 0, as the observation assembler pads)."""

    def __init__(
        self,
        robot: RobotDescription,
        n_cameras: int,
        T_o: int,
        frame_hw: tuple[int, int],
        n_steps: int,
        B: int = 1,
        seed: int = 0,
    ):
        rng = np.random.default_rng(seed)
        h, w = frame_hw
        self.T_o = T_o
        self.frames = [rng.integers(0, 256, (B, n_cameras, h, w, 3), dtype=np.uint8) for _ in range(n_steps)]
        lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
        self.joints = [rng.uniform(lo / 2, hi / 2, size=(B, robot.n_joints)).astype(np.float32) for _ in range(n_steps)]
        self.B, self.N = B, n_cameras

    def obs(self, k: int) -> RuntimeObservation:
        idx = [max(0, j) for j in range(k - self.T_o + 1, k + 1)]
        return {
            IMAGES: np.stack([self.frames[j] for j in idx], axis=1),  # (B, T_o, N, H, W, 3)
            CAMERA_VALID: np.ones((self.B, self.T_o, self.N), bool),
            JOINTS: np.stack([self.joints[j] for j in idx], axis=1),  # (B, T_o, J)
        }


def as_tensors(obs: dict[str, np.ndarray]) -> dict[str, Any]:
    import torch

    return {k: torch.from_numpy(v) for k, v in obs.items()}


# ---- which published figures apply ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Reference:
    """The authors' released code, paper configuration, fp32, random ViT weights, on a 2-core CPU."""

    chunk_s: float = 9.2  # one predict_action: 42 images through the ViT every call, jitter at inference too
    vit_s: float = 7.8
    jitter_s: float = 0.8
    ddim_s: float = 0.75  # 16 steps, 47 ms each
    train_samples_per_s: float = 0.087  # batch 2, 23 s a step
    inference_peak_gb: float = 2.2
    train_peak_gb: float = 3.5


REFERENCE = Reference()


def is_paper_config(cfg: ExperimentConfig) -> bool:
    """The paper's whole-body policy: CLIP ViT-B/16 at 224, 21 cameras, the release's decoder and 16 DDIM steps."""
    p = cfg.policy
    return (
        cfg.encoder.name == "clip-vit-b16"
        and cfg.encoder.input_size in (None, 224)
        and cfg.observation.variant == "whole-body"
        and (p.T_o, p.T_p, p.n_layers, p.d_model, p.n_heads, p.d_ff) == (2, 16, 7, 768, 8, 3072)
        and cfg.diffusion.inference_steps == 16
    )


def is_cpu_profile(cfg: ExperimentConfig) -> bool:
    """experiments/cpu.yaml: EfficientNet-Lite0 at 96, a 4-layer 256-wide decoder."""
    p = cfg.policy
    return (
        cfg.encoder.name == "efficientnet-lite0"
        and cfg.encoder.input_size == 96
        and (p.n_layers, p.d_model) == (4, 256)
    )


def config_summary(cfg: ExperimentConfig, **more: Any) -> dict[str, Any]:
    p = cfg.policy
    return {
        "experiment": cfg.name,
        "encoder": cfg.encoder.name,
        "encoder_weights": cfg.encoder.weights,
        "input_size": cfg.encoder.input_size,
        "variant": cfg.observation.variant,
        "decoder": f"{p.n_layers}x{p.d_model} ({p.n_heads} heads, ffn {p.d_ff})",
        "T_o": p.T_o,
        "T_p": p.T_p,
        "ddim_steps": cfg.diffusion.inference_steps,
        "paper_config": is_paper_config(cfg),
        **more,
    }
