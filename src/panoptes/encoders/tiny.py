"""``tiny-cnn``: a three-layer CNN (32 px in, 32 features out) for fast tests and smoke runs.

Random init unless ``encoder.weights`` names a state-dict file of the same network.
"""

from __future__ import annotations

from torch import nn

from panoptes.catalogue import encoders
from panoptes.config import EncoderConfig
from panoptes.encoders.base import (
    RANDOM_WEIGHTS,
    EncoderSpec,
    VisionEncoder,
    existing_file,
    load_strict,
    read_state_dict,
)

TINY_SPEC = EncoderSpec(input_size=32, mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25), colour_order="RGB", feature_dim=32)


def tiny_cnn_backbone(width: int = 16, feature_dim: int = 32) -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(3, width, 3, stride=2, padding=1),  # (N, w, S/2, S/2)
        nn.GELU(),
        nn.Conv2d(width, 2 * width, 3, stride=2, padding=1),  # (N, 2w, S/4, S/4)
        nn.GELU(),
        nn.Conv2d(2 * width, feature_dim, 3, stride=2, padding=1),  # (N, F, S/8, S/8)
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),  # (N, F)
    )


@encoders.register("tiny-cnn")
def tiny_cnn(cfg: EncoderConfig) -> VisionEncoder:
    spec = TINY_SPEC.with_input_size(cfg.input_size)
    backbone = tiny_cnn_backbone(feature_dim=spec.feature_dim)
    weights = None
    if cfg.weights not in (None, RANDOM_WEIGHTS):
        weights = existing_file(cfg.weights, cfg.name)
        load_strict(backbone, read_state_dict(weights), weights)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=backbone, weights_file=weights)
