"""A frozen convolutional encoder's inference copy: batch norms folded into their convolutions, weights
and activations in channels-last layout.

A frozen encoder's batch norm is a fixed affine map, so it folds into the convolution before it
(``w * g / sqrt(var + eps)``, ``beta + (b - mean) * g / sqrt(var + eps)``) and its pass over the
activations disappears; channels-last lets oneDNN run the depthwise convolutions without layout
changes. ``panoptes bench encoder --baseline`` measures the copy against the eager network on a
machine; docs/results.md keeps the figures.

The copy is built from the encoder's own modules and checked against them on one random batch before
it is used; where the network's structure hides a pair (a norm that does not directly follow its
convolution among its siblings), that pair is simply left as it is.
"""

from __future__ import annotations

import copy
import logging

import torch
from torch import nn

log = logging.getLogger(__name__)


def _act_of(bn: nn.BatchNorm2d) -> nn.Module:
    """What is left of a batch norm once its affine map is folded away: timm's ``BatchNormAct2d`` keeps
    its dropout and activation after the normalisation; a plain ``BatchNorm2d`` keeps nothing."""
    rest = [m for name in ("drop", "act") if isinstance(m := getattr(bn, name, None), nn.Module)]
    return nn.Sequential(*rest) if rest else nn.Identity()


@torch.no_grad()
def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> None:
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps) if bn.affine else 1.0 / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias if bn.affine else torch.zeros_like(bn.running_mean)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    conv.weight.copy_(conv.weight * scale.reshape(-1, 1, 1, 1))
    new_bias = shift + (bias - bn.running_mean) * scale
    if conv.bias is None:
        conv.bias = nn.Parameter(new_bias, requires_grad=False)
    else:
        conv.bias.copy_(new_bias)


def fold_batch_norms(module: nn.Module) -> int:
    """Fold, in place, every eval-mode ``BatchNorm2d`` that directly follows a ``Conv2d`` among its
    siblings (registration order, which is the order the network applies them in timm's and
    torchvision's convnets). -> how many were folded."""
    folded = 0
    for parent in module.modules():
        children = list(parent.named_children())
        for (_, a), (name, b) in zip(children, children[1:]):
            if (
                isinstance(a, nn.Conv2d)
                and type(b).__name__ in ("BatchNorm2d", "BatchNormAct2d")
                and b.track_running_stats
                and b.running_mean is not None
                and a.out_channels == b.num_features
            ):
                _fold(a, b)
                setattr(parent, name, _act_of(b))
                folded += 1
    return folded


def inference_copy(backbone: nn.Module, input_size: int, *, atol: float = 1e-3) -> nn.Module | None:
    """The folded, channels-last copy of an eval-mode float32 ``backbone``, or None when it would not pay (no
    norm to fold), its weights are not float32, or it does not reproduce the backbone on a random batch (within ``atol`` relative to the
    output's scale: both are float32 arithmetic, in another order)."""
    if any(p.dtype != torch.float32 for p in backbone.parameters()):  # a bf16-cast copy (the engine's) stays
        return None
    fast = copy.deepcopy(backbone).eval()
    for p in fast.parameters():
        p.requires_grad_(False)
    n = fold_batch_norms(fast)
    if n == 0:
        return None
    fast = fast.to(memory_format=torch.channels_last)
    device = next(backbone.parameters()).device
    x = torch.randn(2, 3, input_size, input_size, generator=torch.Generator().manual_seed(0)).to(device)
    with torch.no_grad():
        want = backbone(x)
        got = fast(x.contiguous(memory_format=torch.channels_last))
    err = float((want - got).abs().max() / want.abs().max().clamp_min(1e-6))
    if not torch.isfinite(got).all() or err > atol:
        log.warning("the folded encoder copy differs from the network by %.2g (relative); using the network", err)
        return None
    log.debug("encoder inference copy: %d batch norms folded, channels-last (relative difference %.1g)", n, err)
    return fast
