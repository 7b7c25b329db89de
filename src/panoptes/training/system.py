"""The Lightning system: wires the policy to its loss, optimiser, schedule and validation.

The policy itself (encoder, pose encoding, diffusion transformer) is a plain ``nn.Module``; this module
owns training concerns only. ``forward`` is inference.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch

from panoptes.config import ExperimentConfig, LRSchedule
from panoptes.data.statistics import NormalizerStats
from panoptes.keys import ACTION, LOSS, Batch, PolicyObservation
from panoptes.policy.model import WholeBodyPolicy
from panoptes.robot.description import RobotDescription
from panoptes.training.checkpoint import CHECKPOINT_KEY, check_fits, finish_checkpoint, restore_frozen_encoder

__all__ = ["CHECKPOINT_KEY", "PolicySystem"]

DIFFUSERS_SCHEDULES = {LRSchedule.COSINE: "cosine", LRSchedule.CONSTANT: "constant_with_warmup"}


class PolicySystem(pl.LightningModule):
    def __init__(
        self, cfg: ExperimentConfig, robot: RobotDescription, stats: NormalizerStats | dict | None = None
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.robot = robot
        self.policy = WholeBodyPolicy(cfg, robot, stats)
        self.stats = None if stats is None else NormalizerStats.coerce(stats)

    def set_stats(self, stats: NormalizerStats | dict) -> None:
        self.stats = NormalizerStats.coerce(stats)
        self.policy.set_stats(self.stats)

    def forward(self, obs: PolicyObservation) -> torch.Tensor:
        return self.policy.predict_action(obs)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        out = self.policy.compute_loss(batch)
        bs = batch[ACTION].shape[0]
        self.log("train/loss", out[LOSS], prog_bar=True, on_step=True, on_epoch=True, batch_size=bs)
        return out[LOSS]

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        bs = batch[ACTION].shape[0]
        out = self.policy.compute_loss(batch)  # eval mode: no blink, no jitter
        self.log("val/loss", out[LOSS], prog_bar=True, batch_size=bs, sync_dist=True)
        # Sampled-action error: run the full denoising loop and compare with the demonstration.
        gen = torch.Generator(device=batch[ACTION].device).manual_seed(batch_idx)
        pred = self.policy.predict_action(batch, generator=gen)  # (B, T_p, J)
        err = pred - batch[ACTION]
        self.log("val/action_mse", err.pow(2).mean(), batch_size=bs, sync_dist=True)
        self.log("val/action_mae_rad", err.abs().mean(), batch_size=bs, sync_dist=True)
        T_a = self.cfg.policy.T_a
        self.log("val/executed_mae_rad", err[:, :T_a].abs().mean(), batch_size=bs, sync_dist=True)

    def configure_optimizers(self) -> Any:
        from diffusers.optimization import get_scheduler

        o = self.cfg.optim
        params = [p for p in self.policy.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        name = DIFFUSERS_SCHEDULES[o.schedule]
        sched = get_scheduler(name, opt, num_warmup_steps=min(o.warmup_steps, total // 2), num_training_steps=total)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Runs after the callbacks' hooks (the EMA's swaps its average into state_dict first).
        finish_checkpoint(checkpoint, self.cfg, self.robot, self.policy, self.stats)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        restore_frozen_encoder(checkpoint, self.policy)  # resuming: the frozen encoder is not in the file
        check_fits(self, checkpoint["state_dict"], "the checkpoint being resumed")  # before Lightning loads it
