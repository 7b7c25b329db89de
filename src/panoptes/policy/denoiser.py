"""A faster denoiser for inference: the same network, the cross-attention keys and values of the
observation memory computed once per chunk instead of once per denoising step.

The memory a denoising step cross-attends to is ``[diffusion-step token | observation memory]``
(``WholeBodyPolicy.denoise``); only the first token changes between the steps of a chunk. So per
decoder layer the keys and values of the T_o + T_o * N observation tokens (44 of 45 for the paper) are
projected once (``bind``), and each step projects only its step token, or takes it from a cache: a
step token depends on the step number alone. The layer math is not repeated here: the decoder layers'
own cache path (``transformer.DecoderLayer.memory_kv`` / ``forward_cached``, which their ``forward`` and
so training run too) does the work, and this class only decides what is computed when. Attention runs
through ``scaled_dot_product_attention``; ``step`` is a function of tensors only, so ``torch.compile``
can take it. It needs ``DiffusionTransformer``'s ``DecoderLayer``s in eval mode; anything else raises.

It is not bitwise the module path (a different summation order: about 1e-6 relative in fp32), so the
inference engine uses it only off its exact mode. Under autocast the layers' split in-projections are
cast once when it is built (``DecoderLayer.in_projections``): rebuild it after changing the weights.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from panoptes.policy.transformer import DecoderLayer, LayerKV, cat_keep, cat_kv

STEP_KV_KEPT = 4096  # step-token keys/values kept (one per DDIM step number and dtype)


class CachedKVDenoiser:
    def __init__(self, policy: nn.Module, dtype: torch.dtype | None = None, compile: bool = False) -> None:
        """``dtype``: the autocast dtype the steps will run under (None: no autocast). The packed
        in-projections are split per q, k, v; slices are not leaf tensors, which autocast would cast
        again at every call, so under autocast they are cast here, once."""
        self.policy = policy
        self.transformer = policy.transformer
        self.decoder = self.transformer.decoder
        for layer in self.decoder.layers:
            _check_layer(layer)
        self.projections = [layer.in_projections(dtype) for layer in self.decoder.layers]
        self._step: Callable[..., torch.Tensor] = torch.compile(self.step, dynamic=False) if compile else self.step
        self._step_kv: dict[tuple, list[LayerKV]] = {}

    def bind(self, memory: torch.Tensor, mask: torch.Tensor) -> Callable[..., torch.Tensor]:
        """The denoiser for one chunk: ``fn(sample, steps, memory, mask)`` as ``WholeBodyPolicy.denoise``,
        for the ``memory`` (B, L, d) and ``mask`` (B, L) given here (the call's own are ignored)."""
        kv = self.memory_kv(memory, mask)
        keep: list[torch.Tensor | None] = []  # [step token | memory]'s keep-mask, the same every step

        def denoise(sample: torch.Tensor, steps: torch.Tensor, _memory=None, _mask=None) -> torch.Tensor:
            step_kv = self.step_kv(steps)
            if not keep:
                keep.append(cat_keep(step_kv[0], kv[0]))
            return self._step(sample, kv, step_kv, keep[0])

        return denoise

    def step_kv(self, steps: torch.Tensor) -> list[LayerKV]:
        """Per layer, the cross-attention key and value of the diffusion-step token (B, H, 1, d / H).
        They depend on the step number and the weights only, and a chunk's DDIM steps are the same
        every chunk, so they are computed once per step number (and autocast dtype), not per call."""
        dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else None
        key = (tuple(steps.tolist()), dtype, steps.device)
        hit = self._step_kv.get(key)
        if hit is None:
            if len(self._step_kv) >= STEP_KV_KEPT:
                self._step_kv.clear()
            token = self.policy.step_token(steps)  # (B, 1, d); never masked
            hit = self._step_kv[key] = self.decoder.memory_kv(token, None, self.projections)
        return hit

    def memory_kv(self, memory: torch.Tensor, mask: torch.Tensor) -> list[LayerKV]:
        """Per layer, the cross-attention keys, values and keep-mask of the observation memory."""
        return self.decoder.memory_kv(memory, mask, self.projections)

    def step(
        self, sample: torch.Tensor, memory_kv: list[LayerKV], step_kv: list[LayerKV], keep: torch.Tensor | None
    ) -> torch.Tensor:
        """noisy actions (B, T_p, J), the chunk's memory keys/values, the step token's (``step_kv``) and
        their joined keep-mask (``cat_keep``) -> (B, T_p, J): the transformer on ``[step token | memory]``,
        as ``WholeBodyPolicy.denoise``."""
        kv = [cat_kv(s, m, keep=keep) for s, m in zip(step_kv, memory_kv, strict=True)]
        return self.transformer.forward_cached(sample, kv, self.projections)


def _check_layer(layer: nn.Module) -> None:
    ok = (
        isinstance(layer, DecoderLayer)
        and not layer.training
        and layer.self_attn._qkv_same_embed_dim
        and layer.multihead_attn._qkv_same_embed_dim
        and layer.self_attn.bias_k is None
        and layer.multihead_attn.bias_k is None
    )
    if not ok:
        raise TypeError(
            "CachedKVDenoiser reads DiffusionTransformer's DecoderLayer in eval mode; "
            f"got {layer!r} (training={layer.training}). Use the engine's exact mode for other decoders."
        )
