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


def denoise_from_noise(
    noise_scheduler: Any, n_steps: int, shape: tuple[int, ...], denoise, memory, mask, generator=None
):
    """The reverse-diffusion loop both policy architectures run: noise of ``shape`` drawn where
    ``generator`` lives, then ``n_steps`` scheduler steps of ``denoise(sample, steps, memory, mask)``
    (its output used as float32) -> the normalised sample. A scheduler per call: ``set_timesteps``
    mutates it, and inference may run beside training/validation."""
    import torch

    B, device = shape[0], memory.device
    scheduler = type(noise_scheduler).from_config(noise_scheduler.config)
    scheduler.set_timesteps(n_steps, device=device)
    noise_device = generator.device if generator is not None else device
    sample = torch.randn(shape, generator=generator, device=noise_device).to(device)
    for t in scheduler.timesteps:
        prediction = denoise(sample, t.expand(B), memory, mask).float()
        sample = scheduler.step(prediction, t, sample, generator=generator).prev_sample
    return sample
