"""The RoboPanoptes release's image encoder, for running the authors' weights (``policy.arch:
robopanoptes-release``).

``release-vit-b16`` is timm's ``vit_base_patch16_clip_224`` (docs/formats.md §2.4): patch 16, 12 blocks,
pre-norm, **exact GELU** (not CLIP's QuickGELU), no patch bias; the feature is the class token after
the final norm. The release fed it **BGR** frames normalised with **ImageNet** mean/std (§1.4, §2.6),
so the spec says exactly that: the weights were trained on those inputs. ``release-vit-tiny`` is the
same design, 48 wide and 2 blocks deep, for tests.

Weights come with the imported checkpoint (``panoptes checkpoint import robopanoptes``); a local file
holding just the ViT's state dict (timm key names) is accepted too.
"""

from __future__ import annotations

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
from panoptes.errors import MissingFileError


def _release_vit(cfg: EncoderConfig, *, width: int, depth: int, heads: int) -> VisionEncoder:
    from timm.models.vision_transformer import VisionTransformer

    spec = EncoderSpec(
        input_size=224, mean=IMAGENET_MEAN, std=IMAGENET_STD, colour_order="BGR", feature_dim=width
    ).with_input_size(cfg.input_size)
    if cfg.weights is None:
        raise MissingFileError(
            f"encoder {cfg.name!r} has no weights of its own: they come with the release checkpoint. Import it "
            "with `panoptes checkpoint import robopanoptes sweep.ckpt --out sweep-panoptes.ckpt`, or set "
            "encoder.weights to a file holding the ViT's state dict (encoder.weights=random for tests)"
        )
    backbone = VisionTransformer(
        img_size=spec.input_size,
        patch_size=16,
        embed_dim=width,
        depth=depth,
        num_heads=heads,
        pre_norm=True,  # CLIP's ln_pre: timm's norm_pre, and no bias on the patch projection
        num_classes=0,
        global_pool="token",  # the class token after the final norm
    )
    weights = None if cfg.weights == RANDOM_WEIGHTS else existing_file(cfg.weights, cfg.name)
    if weights is not None:
        load_strict(backbone, read_state_dict(weights), weights)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=backbone, weights_file=weights)


@encoders.register("release-vit-b16")
def release_vit_b16(cfg: EncoderConfig) -> VisionEncoder:
    return _release_vit(cfg, width=768, depth=12, heads=12)


@encoders.register("release-vit-tiny")
def release_vit_tiny(cfg: EncoderConfig) -> VisionEncoder:
    return _release_vit(cfg, width=48, depth=2, heads=2)
