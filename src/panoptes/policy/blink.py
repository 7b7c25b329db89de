"""Blink training: cameras dropped at random while training, so a failed camera at runtime is familiar.

Each camera at each observation step is dropped independently with probability p (the paper's 5 %;
the release instead blacked out a camera's whole observation window). Two ways to drop one:
- ``mask``: the camera's token is removed from cross-attention (key padding), exactly the input the
  runtime gives for a camera whose frame is stale or missing (``camera_valid = False``);
- ``black``: its image becomes a black frame and its pose token is kept (the paper's description).
"""

from __future__ import annotations

import torch


def blink_mask(
    shape: tuple[int, ...], p: float, *, device=None, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Bool (B, T_o, N_cam): True where a camera is dropped at that observation step."""
    if not 0 <= p < 1:
        raise ValueError(f"blink probability must be in [0, 1), got {p}")
    if p == 0:
        return torch.zeros(shape, dtype=torch.bool, device=device)
    u = torch.rand(shape, generator=generator, device=generator.device if generator is not None else device)
    return (u < p).to(device)


def black_out_images(images: torch.Tensor, dropped: torch.Tensor) -> torch.Tensor:
    """uint8 (B, T_o, N, H, W, 3) with dropped cameras' frames set to black."""
    return images.masked_fill(dropped[..., None, None, None], 0)


def black_out_features(features: torch.Tensor, dropped: torch.Tensor, black: torch.Tensor) -> torch.Tensor:
    """(B, T_o, N, F) with dropped cameras' features replaced by ``black`` (F,), a black frame's feature."""
    return torch.where(dropped[..., None], black.to(features.dtype), features)
