"""Noise schedulers: registry ``panoptes.catalogue.noise_schedulers``, built from diffusers.

Entries are factories ``(cfg: DiffusionConfig) -> scheduler``. The release used DDIM with 50 training
steps, squared-cosine betas, epsilon prediction and sample clipping; DDPM is the original sampler.
"""

from __future__ import annotations

from typing import Any

from panoptes.catalogue import noise_schedulers
from panoptes.config import DiffusionConfig


@noise_schedulers.register("ddim")
def ddim(cfg: DiffusionConfig) -> Any:
    from diffusers import DDIMScheduler

    return DDIMScheduler(
        num_train_timesteps=cfg.train_steps,
        beta_schedule=cfg.beta_schedule.value,
        prediction_type=cfg.prediction_type.value,
        clip_sample=cfg.clip_sample,
        set_alpha_to_one=True,
        steps_offset=0,
    )


@noise_schedulers.register("ddpm")
def ddpm(cfg: DiffusionConfig) -> Any:
    from diffusers import DDPMScheduler

    return DDPMScheduler(
        num_train_timesteps=cfg.train_steps,
        beta_schedule=cfg.beta_schedule.value,
        prediction_type=cfg.prediction_type.value,
        clip_sample=cfg.clip_sample,
        variance_type="fixed_small",
    )


def build_noise_scheduler(cfg: DiffusionConfig) -> Any:
    return noise_schedulers.get(cfg.scheduler.value)(cfg)
