"""``resnet34-scratch``: the paper's "ResNet Encoder" baseline, a ResNet-34 trained from scratch.

torchvision's ResNet-34 with the classifier removed: global-average-pooled 512-d features. Random init
by default (``encoder.weights: null`` or ``random``); a file is loaded strictly (a torchvision-layout
state dict, its ``fc`` ignored). The experiment sets ``encoder.frozen: false`` so it trains with the
policy; the encoder only obeys ``cfg.frozen``.
"""

from __future__ import annotations

from torch import nn

from panoptes.catalogue import encoders
from panoptes.config import EncoderConfig
from panoptes.encoders.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    RANDOM_WEIGHTS,
    EncoderSpec,
    VisionEncoder,
    existing_file,
    load_strict,
    read_state_dict,
)

RESNET34_SPEC = EncoderSpec(input_size=224, mean=IMAGENET_MEAN, std=IMAGENET_STD, colour_order="RGB", feature_dim=512)


@encoders.register("resnet34-scratch")
def resnet34_scratch(cfg: EncoderConfig) -> VisionEncoder:
    from torchvision.models import resnet34

    spec = RESNET34_SPEC.with_input_size(cfg.input_size)
    backbone = resnet34(weights=None)
    backbone.fc = nn.Identity()  # (N, 512) after global average pooling
    weights = None
    if cfg.weights not in (None, RANDOM_WEIGHTS):
        weights = existing_file(cfg.weights, cfg.name)
        state = {k: v for k, v in read_state_dict(weights).items() if not k.startswith("fc.")}
        load_strict(backbone, state, weights)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=backbone, weights_file=weights)
