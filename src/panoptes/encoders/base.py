"""The vision-encoder interface every registered encoder implements, and the helpers they share.

An encoder is a ``VisionEncoder``: a backbone (normalised pixels -> one feature vector per image) plus
the spec its transforms are derived from (input size, mean/std, colour order). Registry entries are
factories ``(cfg: EncoderConfig) -> VisionEncoder``; ``build_encoder`` looks the name up and freezes
the result when ``cfg.frozen``, so factories (plugins included) never deal with freezing.

Weights: ``cfg.weights`` is a local file, or ``"random"`` for random init (tests, and checkpoints that
carry the weights themselves). Each family documents what ``None`` means: an environment variable read
at build time (CLIP, DINO), the file a PyPI package ships (EfficientNet-Lite0), or training from
scratch (ResNet-34, tiny). Nothing ever falls back to random weights silently.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from panoptes.catalogue import encoders
from panoptes.config import EncoderConfig
from panoptes.errors import ConfigError, MissingFileError, torch_file_problem

RANDOM_WEIGHTS = "random"


class ColourOrder(StrEnum):
    """What the network wants; inputs are always RGB."""

    RGB = "RGB"
    BGR = "BGR"


CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True, kw_only=True)
class EncoderSpec:
    input_size: int  # square side the network expects
    mean: tuple[float, float, float]  # in the network's colour order
    std: tuple[float, float, float]
    colour_order: ColourOrder  # what the network wants ("RGB" or "BGR" accepted); inputs are always RGB
    feature_dim: int

    def __post_init__(self) -> None:
        if self.input_size < 1 or self.feature_dim < 1:
            raise ValueError(f"input_size and feature_dim must be positive, got {self.input_size}, {self.feature_dim}")
        if self.colour_order not in set(ColourOrder):
            raise ValueError(f"colour_order must be one of {[c.value for c in ColourOrder]}, got {self.colour_order!r}")
        object.__setattr__(self, "colour_order", ColourOrder(self.colour_order))
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(f"mean and std need 3 values each (std > 0), got {self.mean}, {self.std}")

    def with_input_size(self, size: int | None) -> EncoderSpec:
        """The spec with ``EncoderConfig.input_size`` applied (``None`` keeps the network's own size)."""
        if size is None:
            return self
        return EncoderSpec(
            input_size=size, mean=self.mean, std=self.std, colour_order=self.colour_order, feature_dim=self.feature_dim
        )


class VisionEncoder(nn.Module):
    """uint8 RGB images -> ``resize`` -> float [0, 1] -> ``normalize`` -> ``forward`` -> (N, feature_dim).

    The three steps are separate so the policy can colour-jitter between ``resize`` and ``normalize``
    and a feature cache can batch them. ``weights_file`` is the file the weights came from (``None``:
    random init), which ``identity`` reports for cache keys.

    ``fold_for_inference``: once frozen, run a copy with the batch norms folded into the convolutions,
    in channels-last layout (``panoptes.encoders.inference``); the module itself, its state dict and
    checkpoints are unchanged. For convnets; the copy is rebuilt whenever a weight or buffer changes.
    """

    def __init__(
        self,
        *,
        name: str,
        spec: EncoderSpec,
        backbone: nn.Module,
        weights_file: Path | None,
        center_crop: bool = True,
        fold_for_inference: bool = False,
    ) -> None:
        super().__init__()
        self.name = name
        self.spec = spec
        self.backbone = backbone
        self.weights_file = weights_file
        self.center_crop = center_crop
        self.frozen = False
        self.fold_for_inference = fold_for_inference
        self.register_buffer("_mean", torch.tensor(spec.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(spec.std).view(1, 3, 1, 1), persistent=False)

    # ---- transforms, derived from the spec ------------------------------------------------------------
    def resize(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) RGB -> float (N, 3, S, S) in [0, 1]: square centre crop, then resize."""
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"expected uint8 images (N, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        _, h, w, _ = images.shape
        if self.center_crop and h != w:
            s = min(h, w)
            top, left = (h - s) // 2, (w - s) // 2
            images = images[:, top : top + s, left : left + s]
        x = images.to(self._mean.device).permute(0, 3, 1, 2).float().div_(255.0)  # (N, 3, h, w)
        size = self.spec.input_size
        if x.shape[-2:] != (size, size):
            # Antialiased bilinear: a plain bilinear downscale of 480 -> 224 aliases badly.
            x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        return x

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """float [0, 1] RGB (N, 3, S, S) -> network input (colour order, mean/std)."""
        if self.spec.colour_order is ColourOrder.BGR:
            x = x.flip(1)
        return (x - self._mean.to(x.dtype)) / self._std.to(x.dtype)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """normalised (N, 3, S, S) -> (N, feature_dim)."""
        fast = self._inference_backbone() if self.frozen and self.fold_for_inference else None
        out = self.backbone(pixels) if fast is None else fast(pixels.contiguous(memory_format=torch.channels_last))
        if out.ndim != 2 or out.shape[1] != self.spec.feature_dim:
            raise RuntimeError(
                f"encoder {self.name!r} returned shape {tuple(out.shape)}, its spec says (N, {self.spec.feature_dim})"
            )
        return out

    def _inference_backbone(self) -> nn.Module | None:
        """The folded copy for the backbone's current weights (built on first use, and again after any
        weight or buffer changed: a load, a move, an in-place edit), or None where it does not apply."""
        from panoptes.encoders.inference import inference_copy

        tensors = [*self.backbone.parameters(), *self.backbone.buffers()]
        key = tuple((t.device, t.dtype, t.data_ptr(), t._version) for t in tensors)
        have = self.__dict__.get("_fast")  # not a submodule: no state dict entry, no parameters
        if have is None or have[0] != key:
            have = self.__dict__["_fast"] = (key, inference_copy(self.backbone, self.spec.input_size))
        return have[1]

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> (N, feature_dim), no augmentation."""
        return self(self.normalize(self.resize(images)))

    def black_feature(self) -> torch.Tensor:
        """(feature_dim,): the feature of an all-black frame (what a blacked-out camera looks like)."""
        size = self.spec.input_size
        black = torch.zeros(1, 3, size, size, device=self._mean.device, dtype=self._mean.dtype)
        return self(self.normalize(black))[0]

    # ---- freezing -----------------------------------------------------------------------------------
    def freeze(self) -> VisionEncoder:
        """No gradients, and eval mode for good (batch-norm statistics and dropout stay fixed)."""
        self.frozen = True
        for p in self.parameters():
            p.requires_grad_(False)
        return self.train(False)

    def train(self, mode: bool = True) -> VisionEncoder:
        return super().train(mode and not self.frozen)

    # ---- what a feature cache keys on ---------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        if self.weights_file is not None:
            st = self.weights_file.stat()
            weights: dict[str, Any] = {"file": str(self.weights_file), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
        else:  # random init: only the values themselves identify it
            digest = hashlib.sha256()
            for t in self.state_dict().values():
                digest.update(t.detach().cpu().reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
            weights = {"random": digest.hexdigest()[:16]}
        return {
            "name": self.name,
            "weights": weights,
            "spec": asdict(self.spec) | {"colour_order": self.spec.colour_order.value},
            "input_size": self.spec.input_size,
            "center_crop": self.center_crop,
            "frozen": self.frozen,
            **({"inference": "batch norms folded, channels-last"} if self.fold_for_inference else {}),
        }


def build_encoder(cfg: EncoderConfig, *, center_crop: bool = True) -> VisionEncoder:
    """``catalogue.encoders.get(cfg.name)(cfg)``, frozen when ``cfg.frozen``.

    ``center_crop`` is ``ObservationConfig.center_crop`` (how ``resize`` treats non-square frames).
    """
    encoder = encoders.get(cfg.name)(cfg)
    if not isinstance(encoder, VisionEncoder):
        raise TypeError(f"encoder factory {cfg.name!r} returned {type(encoder).__name__}, not a VisionEncoder")
    if cfg.input_size is not None and encoder.spec.input_size != cfg.input_size:
        raise ValueError(
            f"encoder {cfg.name!r} ignored encoder.input_size={cfg.input_size} (its spec says "
            f"{encoder.spec.input_size}); its factory must apply EncoderSpec.with_input_size(cfg.input_size)"
        )
    encoder.center_crop = center_crop
    return encoder.freeze() if cfg.frozen else encoder


# ---- weights --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class WeightsHelp:
    """What to tell a user whose weights file is missing."""

    env_var: str  # read at build time, never at import
    expected: str  # which file
    how_to_get: str  # how to obtain it on a machine with internet


def resolve_weights(cfg: EncoderConfig, how: WeightsHelp) -> Path | None:
    """``cfg.weights`` or ``$env_var`` -> an existing file; ``"random"`` -> None. Missing: raises."""
    choice = cfg.weights if cfg.weights is not None else os.environ.get(how.env_var) or None
    if choice == RANDOM_WEIGHTS:
        return None
    if choice is None:
        raise MissingFileError(
            f"encoder {cfg.name!r} needs pretrained weights, and neither encoder.weights nor ${how.env_var} "
            f"names a file. Expected: {how.expected}. {how.how_to_get} Then set encoder.weights=/path/to/file "
            f"or export {how.env_var}=/path/to/file (encoder.weights=random gives random init, for tests only)."
        )
    return existing_file(choice, cfg.name, how)


def existing_file(path: str | Path, name: str, how: WeightsHelp | None = None) -> Path:
    p = Path(path).expanduser().resolve()
    if not p.is_file():
        hint = f" Expected: {how.expected}. {how.how_to_get}" if how else ""
        raise MissingFileError(f"weights file {p} for encoder {name!r} does not exist.{hint}")
    return p


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from ``.safetensors`` or a torch file (tensors only: ``weights_only=True``)."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, not a torch file, pickled code: torch's own errors omit the path
        raise ConfigError(
            f"weights file {path} is not a loadable weights file ({torch_file_problem(path, e)})",
            hint="give a .safetensors or a torch file of tensors (a state dict), or encoder.weights=random",
        ) from None
    for key in ("state_dict", "model"):  # common wrappers around the weights
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ConfigError(f"weights file {path} holds a {type(state).__name__}, not a state dict")
    return state


def state_misfit(module: nn.Module, state: dict[str, Any]) -> str | None:
    """Why ``state`` does not load into ``module`` exactly: the first layer whose shape differs (with
    both shapes), else the missing and unexpected keys; None when it fits."""
    own = module.state_dict()
    wrong = [(k, v.shape, own[k].shape) for k, v in state.items() if k in own and getattr(v, "shape", None) is not None
             and tuple(v.shape) != tuple(own[k].shape)]  # fmt: skip
    if wrong:
        k, theirs, ours = wrong[0]
        more = f" (and {len(wrong) - 1} more layer(s))" if len(wrong) > 1 else ""
        return f"layer {k} is {list(theirs)} there and {list(ours)} in this model{more}"
    missing, unexpected = [k for k in own if k not in state], [k for k in state if k not in own]
    if missing or unexpected:
        return f"{len(missing)} layer(s) missing (e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})"
    return None


def load_strict(module: nn.Module, state: dict[str, torch.Tensor], source: Path) -> None:
    """``load_state_dict(strict=True)`` with an error that names the file and the first odd layer."""
    why = state_misfit(module, state)
    if why:
        raise ConfigError(
            f"weights in {source} do not fit {type(module).__name__}: {why}",
            hint="is it the right weights file for this encoder?",
        )
    module.load_state_dict(state, strict=True)


def timm_vit(arch: str, weights: Path | None, *, img_size: int) -> nn.Module:
    """A timm ViT returning the class token after the final norm, (N, 768), optionally loaded from a
    file in any layout timm's ViT checkpoint filter understands (timm, OpenCLIP/OpenAI, DINO)."""
    import timm
    from timm.models.vision_transformer import checkpoint_filter_fn

    model = timm.create_model(arch, pretrained=False, num_classes=0, global_pool="token", img_size=img_size)
    if weights is not None:
        state = checkpoint_filter_fn(read_state_dict(weights), model)  # also resamples pos_embed to img_size
        state = {k: v for k, v in state.items() if not k.startswith("head.")}  # CLIP's projection: unused
        load_strict(model, state, weights)
    return model
