"""``example-fourier-cnn``: colour Fourier features followed by a small CNN, as an out-of-tree encoder.

Each pixel's RGB is lifted to sin/cos of fixed random projections (a Fourier feature map, non-trainable),
then two strided convolutions and global average pooling give a 32-d feature per image.
"""

from __future__ import annotations

import torch
from torch import nn

from panoptes.config import EncoderConfig
from panoptes.encoders import RANDOM_WEIGHTS, EncoderSpec, VisionEncoder

SPEC = EncoderSpec(input_size=32, mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5), colour_order="RGB", feature_dim=32)


class FourierCNN(nn.Module):
    def __init__(self, n_frequencies: int = 8, width: int = 32, feature_dim: int = 32, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("projection", 2.0 * torch.randn(n_frequencies, 3, generator=g))  # (K, 3)
        self.net = nn.Sequential(
            nn.Conv2d(2 * n_frequencies, width, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(width, feature_dim, 3, stride=2, padding=1),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, 3, S, S) -> (N, F)
        angles = torch.einsum("kc,nchw->nkhw", self.projection, x)
        return self.net(torch.cat([angles.sin(), angles.cos()], dim=1))


def example_fourier_cnn(cfg: EncoderConfig) -> VisionEncoder:
    if cfg.weights not in (None, RANDOM_WEIGHTS):
        raise ValueError(f"example-fourier-cnn has no pretrained weights; got encoder.weights={cfg.weights!r}")
    spec = SPEC.with_input_size(cfg.input_size)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=FourierCNN(feature_dim=spec.feature_dim), weights_file=None)
