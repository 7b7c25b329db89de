"""``dino-vit-b16``: the self-supervised DINO ViT-B/16 (Caron et al. 2021), class token (768).

The paper names DINO beside CLIP as a usable foundation encoder. Built with timm's
``vit_base_patch16_224`` and loaded from a local file: Meta's ``dino_vitbase16_pretrain.pth`` or timm's
``model.safetensors`` from the Hugging Face repository ``timm/vit_base_patch16_224.dino`` (same keys).
DINOv2's ViT-B is patch 14 at 518 px, a different network: it would be a separate registry entry.
"""

from __future__ import annotations

from panoptes.catalogue import encoders
from panoptes.config import EncoderConfig
from panoptes.encoders.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    EncoderSpec,
    VisionEncoder,
    WeightsHelp,
    resolve_weights,
    timm_vit,
)

DINO_SPEC = EncoderSpec(input_size=224, mean=IMAGENET_MEAN, std=IMAGENET_STD, colour_order="RGB", feature_dim=768)
DINO_WEIGHTS = WeightsHelp(
    env_var="PANOPTES_DINO_WEIGHTS",
    expected="the DINO ViT-B/16 backbone, model.safetensors from the Hugging Face repository "
    "timm/vit_base_patch16_224.dino, or Meta's dino_vitbase16_pretrain.pth",
    how_to_get="On a machine with internet: `huggingface-cli download timm/vit_base_patch16_224.dino "
    "model.safetensors --local-dir weights/dino-vit-b16` (or fetch https://dl.fbaipublicfiles.com/dino/"
    "dino_vitbase16_pretrain/dino_vitbase16_pretrain.pth), then copy the file here.",
)


@encoders.register("dino-vit-b16")
def dino_vit_b16(cfg: EncoderConfig) -> VisionEncoder:
    spec = DINO_SPEC.with_input_size(cfg.input_size)
    weights = resolve_weights(cfg, DINO_WEIGHTS)
    backbone = timm_vit("vit_base_patch16_224", weights, img_size=spec.input_size)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=backbone, weights_file=weights)
