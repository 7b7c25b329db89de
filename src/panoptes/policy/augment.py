"""Colour jitter with factors drawn independently for every image (training only).

torchvision's ``ColorJitter`` draws one set of factors per call, i.e. per batch of 42 camera images;
here every image gets its own brightness, contrast, saturation and hue, applied in that fixed order,
with torchvision's definitions of each adjustment (so ``adjust`` matches ``adjust_brightness`` & co.).
Inputs and outputs are float RGB in [0, 1], (N, 3, H, W).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import torch

from panoptes.config import JitterConfig

_GREY = (0.2989, 0.587, 0.114)  # torchvision's rgb_to_grayscale weights


def sample_factors(n: int, cfg: JitterConfig, *, device=None, generator: torch.Generator | None = None) -> dict:
    """Per-image factors, each (n,): brightness/contrast/saturation in [max(0, 1 - s), 1 + s], hue in [-h, h]."""

    def uniform(lo: float, hi: float) -> torch.Tensor:
        u = torch.rand(n, generator=generator, device=generator.device if generator is not None else device)
        return (lo + (hi - lo) * u).to(device)

    return {
        "brightness": uniform(max(0.0, 1 - cfg.brightness), 1 + cfg.brightness),
        "contrast": uniform(max(0.0, 1 - cfg.contrast), 1 + cfg.contrast),
        "saturation": uniform(max(0.0, 1 - cfg.saturation), 1 + cfg.saturation),
        "hue": uniform(-cfg.hue, cfg.hue),
    }


def colour_jitter(x: torch.Tensor, cfg: JitterConfig, generator: torch.Generator | None = None) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> jittered, factors drawn per image."""
    return adjust(x, **sample_factors(x.shape[0], cfg, device=x.device, generator=generator))


@dataclass(frozen=True)
class CacheJitter:
    """``colour_jitter`` as the feature cache's hook (``panoptes.data.features.FeatureJitter``): training
    passes it to the data module, so the data room never imports the policy."""

    cfg: JitterConfig

    @property
    def identity(self) -> str:
        fields = {k: getattr(self.cfg, k) for k in ("brightness", "contrast", "saturation", "hue")}
        return f"panoptes.policy.augment.colour_jitter{json.dumps(fields, sort_keys=True)}"

    def __call__(self, images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        return colour_jitter(images, self.cfg, generator=generator)


def adjust(
    x: torch.Tensor, *, brightness: torch.Tensor, contrast: torch.Tensor, saturation: torch.Tensor, hue: torch.Tensor
) -> torch.Tensor:
    """Apply per-image factors (each (N,)) in the order brightness, contrast, saturation, hue."""

    def per_image(f: torch.Tensor) -> torch.Tensor:
        return f.to(x.dtype).view(-1, 1, 1, 1)

    x = (x * per_image(brightness)).clamp(0, 1)
    mean = _grey(x).mean(dim=(-3, -2, -1), keepdim=True)  # (N, 1, 1, 1)
    x = _blend(x, mean, per_image(contrast))
    x = _blend(x, _grey(x), per_image(saturation))
    return _shift_hue(x, hue.to(x.dtype))


def _grey(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(dim=-3)
    return (_GREY[0] * r + _GREY[1] * g + _GREY[2] * b).unsqueeze(-3)  # (N, 1, H, W)


def _blend(x: torch.Tensor, other: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    return (factor * x + (1 - factor) * other).clamp(0, 1)


def _shift_hue(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Rotate the hue of each image by ``shift`` (N,) turns, through HSV."""
    r, g, b = x.unbind(dim=-3)
    maxc, _ = x.max(dim=-3)
    minc, _ = x.min(dim=-3)
    delta = maxc - minc
    s = delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc))
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, h / 6.0, torch.zeros_like(h))
    h = torch.remainder(h + shift.view(-1, 1, 1), 1.0)

    # HSV -> RGB: sector i of the hue circle decides which of v, p, q, t each channel takes.
    v = maxc
    h6 = h * 6.0
    i = torch.floor(h6).clamp(max=5)
    f = h6 - i
    p = v * (1 - s)
    q = v * (1 - s * f)
    t = v * (1 - s * (1 - f))
    i = i.long().unsqueeze(-3)  # (N, 1, H, W)
    choices = torch.stack(
        [
            torch.stack([v, q, p, p, t, v], dim=-3),  # red per sector
            torch.stack([t, v, v, q, p, p], dim=-3),  # green
            torch.stack([p, p, t, v, v, q], dim=-3),  # blue
        ],
        dim=-4,
    )  # (N, 3, 6, H, W)
    return torch.gather(choices, -3, i.unsqueeze(-4).expand(-1, 3, 1, -1, -1)).squeeze(-3)
