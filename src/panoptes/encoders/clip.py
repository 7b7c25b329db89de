"""``clip-vit-b16``: the frozen OpenAI CLIP ViT-B/16 image tower, class token (768), as in the paper.

Built with timm's ``vit_base_patch16_clip_quickgelu_224`` (the architecture OpenAI trained, QuickGELU
included) and loaded from a local file, never from the hub. Accepted files: OpenCLIP's
``open_clip_pytorch_model.bin`` (or ``open_clip_model.safetensors``) or timm's ``model.safetensors``,
both from the Hugging Face repository ``timm/vit_base_patch16_clip_224.openai``. The text tower and the
512-d projection in those files are ignored: the policy uses the 768-d class token after ``ln_post``.
"""

from __future__ import annotations

from panoptes.catalogue import encoders
from panoptes.config import EncoderConfig
from panoptes.encoders.base import (
    CLIP_MEAN,
    CLIP_STD,
    EncoderSpec,
    VisionEncoder,
    WeightsHelp,
    resolve_weights,
    timm_vit,
)

CLIP_SPEC = EncoderSpec(input_size=224, mean=CLIP_MEAN, std=CLIP_STD, colour_order="RGB", feature_dim=768)
CLIP_WEIGHTS = WeightsHelp(
    env_var="PANOPTES_CLIP_WEIGHTS",
    expected="the OpenAI CLIP ViT-B/16 weights, open_clip_pytorch_model.bin (or model.safetensors) from the "
    "Hugging Face repository timm/vit_base_patch16_clip_224.openai",
    how_to_get="On a machine with internet: `huggingface-cli download timm/vit_base_patch16_clip_224.openai "
    "open_clip_pytorch_model.bin --local-dir weights/clip-vit-b16` (or open_clip.create_model('ViT-B-16', "
    "pretrained='openai') and save its state_dict), then copy the file here.",
)


@encoders.register("clip-vit-b16")
def clip_vit_b16(cfg: EncoderConfig) -> VisionEncoder:
    spec = CLIP_SPEC.with_input_size(cfg.input_size)
    weights = resolve_weights(cfg, CLIP_WEIGHTS)
    backbone = timm_vit("vit_base_patch16_clip_quickgelu_224", weights, img_size=spec.input_size)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=backbone, weights_file=weights)
