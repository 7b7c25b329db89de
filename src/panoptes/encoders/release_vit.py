"""The RoboPanoptes release's image encoder, for running the authors' weights (``policy.arch:
robopanoptes-release``).

The release builds its image model with ``timm.create_model(model_name, global_pool='', num_classes=0)``
(``obs_encoder.model_name`` in its cfg; ``vit_base_patch16_clip_224.openai`` by default, docs/formats.md
§2.4). So does this encoder: ``release-vit`` asks timm for the architecture ``encoder.timm_model``
names, and timm's definition decides width, depth, heads, patch, pre-norm, activation and the
LayerNorm eps (CLIP's 1e-5 for the ``*_clip_*`` towers, where timm's plain ViTs use 1e-6). The
feature is the class token after the final norm. The release fed it **BGR** frames normalised with
**ImageNet** mean/std (§1.4, §2.6), so the spec says exactly that: the weights were trained on those
inputs. ``release-vit-b16`` is the same with the architecture fixed to ``vit_base_patch16_clip_224``.

Weights come with the imported checkpoint (``panoptes checkpoint import robopanoptes``); a local file
holding just the ViT's state dict (timm key names) is accepted too.
"""

from __future__ import annotations

from dataclasses import dataclass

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
from panoptes.errors import ConfigError, MissingFileError

RELEASE_DEFAULT_MODEL = "vit_base_patch16_clip_224"  # TransformerObsEncoder's default model_name, untagged


@dataclass(frozen=True, kw_only=True)
class ViTArchitecture:
    """What a timm ViT definition fixes, as its tensors show it."""

    model: str
    width: int
    depth: int
    heads: int
    patch: int
    image_size: int
    tokens: int  # class token + patches: pos_embed's length
    norm_eps: float


def timm_architecture(model_name: str) -> str:
    """``vit_base_patch16_clip_224.openai`` -> ``vit_base_patch16_clip_224``: the tag names pretrained
    weights, which the checkpoint replaces."""
    return model_name.split(".", 1)[0]


def vit_architecture(model_name: str) -> ViTArchitecture:
    """The architecture timm builds for ``model_name``, read off a model on the meta device (no memory,
    no weights). Raises ``ConfigError`` naming the model when timm has none of that name or it is not a
    ViT with a class token (the only image model the release's token layout uses)."""
    import torch

    with torch.device("meta"):
        model = _create_vit(model_name, global_pool="")
    return ViTArchitecture(
        model=timm_architecture(model_name), width=int(model.embed_dim), depth=len(model.blocks), heads=int(model.blocks[0].attn.num_heads),
        patch=int(model.patch_embed.patch_size[0]), image_size=int(model.patch_embed.img_size[0]),
        tokens=int(model.pos_embed.shape[1]), norm_eps=float(model.norm.eps),
    )  # fmt: skip


def _create_vit(model_name: str, **kwargs):
    """``timm.create_model(model_name, pretrained=False, num_classes=0, **kwargs)``, refused with the
    name when timm has no such model or it is not a ViT with a class token."""
    import timm
    from timm.models.vision_transformer import VisionTransformer

    arch = timm_architecture(model_name)
    if not timm.is_model(arch):
        raise ConfigError(
            f"image model {model_name!r}: timm {timm.__version__} has no model {arch!r}; "
            "the release names a timm ViT such as 'vit_base_patch16_clip_224.openai'"
        )
    model = timm.create_model(arch, pretrained=False, num_classes=0, **kwargs)
    if not isinstance(model, VisionTransformer) or model.cls_token is None:
        raise ConfigError(
            f"image model {model_name!r} builds a timm {type(model).__name__}, not a ViT with a class token: "
            "panoptes runs the release's ViT encoders only (their feature is the class token)"
        )
    return model


def _release_vit(cfg: EncoderConfig, model_name: str) -> VisionEncoder:
    if cfg.weights is None:
        raise MissingFileError(
            f"encoder {cfg.name!r} has no weights of its own: they come with the release checkpoint. Import it "
            "with `panoptes checkpoint import robopanoptes sweep.ckpt --out sweep-panoptes.ckpt`, or set "
            "encoder.weights to a file holding the ViT's state dict (encoder.weights=random for tests)"
        )
    size = {} if cfg.input_size is None else {"img_size": cfg.input_size}
    # the release's own call (its global_pool '' and then token 0; "token" pools the same token)
    backbone = _create_vit(model_name, global_pool="token", **size)
    spec = EncoderSpec(
        input_size=int(backbone.patch_embed.img_size[0]), mean=IMAGENET_MEAN, std=IMAGENET_STD,
        colour_order="BGR", feature_dim=int(backbone.embed_dim),
    )  # fmt: skip
    weights = None if cfg.weights == RANDOM_WEIGHTS else existing_file(cfg.weights, cfg.name)
    if weights is not None:
        load_strict(backbone, read_state_dict(weights), weights)
    return VisionEncoder(name=cfg.name, spec=spec, backbone=backbone, weights_file=weights)


@encoders.register("release-vit")
def release_vit(cfg: EncoderConfig) -> VisionEncoder:
    return _release_vit(cfg, cfg.timm_model or RELEASE_DEFAULT_MODEL)


@encoders.register("release-vit-b16")
def release_vit_b16(cfg: EncoderConfig) -> VisionEncoder:
    if cfg.timm_model not in (None, RELEASE_DEFAULT_MODEL):
        raise ConfigError(
            f"encoder.timm_model {cfg.timm_model!r} with encoder release-vit-b16 ({RELEASE_DEFAULT_MODEL}): "
            "use encoder.name=release-vit for another architecture"
        )
    return _release_vit(cfg, RELEASE_DEFAULT_MODEL)
