"""A faster denoiser for inference: the same network, the cross-attention keys and values of the
observation memory computed once per chunk instead of once per denoising step.

The memory a denoising step cross-attends to is ``[diffusion-step token | observation memory]``
(``WholeBodyPolicy.denoise``); only the first token changes between the steps of a chunk. So per
decoder layer the keys and values of the T_o + T_o * N observation tokens (44 of 45 for the paper) are
projected once (``bind``), and each step projects only its step token. Attention runs through
``scaled_dot_product_attention`` on the layers' own weights, with less per-call work than
``nn.MultiheadAttention``; ``step`` is a function of tensors only, so ``torch.compile`` can take it.
It reads ``nn.TransformerDecoderLayer`` with ``norm_first=True`` and GELU, in eval mode (no dropout),
which is what ``DiffusionTransformer`` builds; anything else raises.

It is not bitwise the module path (a different summation order: about 1e-6 relative in fp32), so the
inference engine uses it only off its exact mode. The weights are read when it is built: rebuild it
after changing them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

STEP_KV_KEPT = 4096  # step-token keys/values kept (one per DDIM step number and dtype)
KV = tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]  # per-layer memory keys, values; attention mask


class CachedKVDenoiser:
    def __init__(self, policy: nn.Module, dtype: torch.dtype | None = None, compile: bool = False) -> None:
        """``dtype``: the autocast dtype the steps will run under (None: no autocast). The packed
        in-projections are split per q, k, v; slices are not leaf tensors, which autocast would cast
        again at every call, so under autocast they are cast here, once."""
        self.policy = policy
        self.transformer = policy.transformer
        self.layers = list(self.transformer.decoder.layers)
        for layer in self.layers:
            _check_layer(layer)
        self.n_heads = self.layers[0].multihead_attn.num_heads
        self.self_qkv = [_split_in_proj(layer.self_attn, dtype) for layer in self.layers]
        self.cross_qkv = [_split_in_proj(layer.multihead_attn, dtype) for layer in self.layers]
        self._step: Callable[..., torch.Tensor] = torch.compile(self.step, dynamic=False) if compile else self.step
        self._step_kv: dict[tuple, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}

    def bind(self, memory: torch.Tensor, mask: torch.Tensor) -> Callable[..., torch.Tensor]:
        """The denoiser for one chunk: ``fn(sample, steps, memory, mask)`` as ``WholeBodyPolicy.denoise``,
        for the ``memory`` (B, L, d) and ``mask`` (B, L) given here (the call's own are ignored)."""
        kv = self.memory_kv(memory, mask)
        return lambda sample, steps, _memory=None, _mask=None: self._step(sample, steps, *kv, *self.step_kv(steps))

    def step_kv(self, steps: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per layer, the cross-attention key and value of the diffusion-step token (B, H, 1, d / H).
        They depend on the step number and the weights only, and a chunk's DDIM steps are the same
        every chunk, so they are computed once per step number (and autocast dtype), not per call."""
        dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else None
        key = (tuple(steps.tolist()), dtype, steps.device)
        hit = self._step_kv.get(key)
        if hit is None:
            if len(self._step_kv) >= STEP_KV_KEPT:
                self._step_kv.clear()
            token = self.policy.step_token(steps)  # (B, 1, d)
            keys = [self._heads(F.linear(token, *wk)) for _, wk, _ in self.cross_qkv]
            values = [self._heads(F.linear(token, *wv)) for _, _, wv in self.cross_qkv]
            hit = self._step_kv[key] = (keys, values)
        return hit

    def memory_kv(self, memory: torch.Tensor, mask: torch.Tensor) -> KV:
        keys, values = [], []
        for _, wk, wv in self.cross_qkv:
            keys.append(self._heads(F.linear(memory, *wk)))
            values.append(self._heads(F.linear(memory, *wv)))
        B = memory.shape[0]
        # True = attend (SDPA's boolean convention): the step token always, the memory where not masked.
        keep = torch.cat([mask.new_ones(B, 1), ~mask], dim=1)[:, None, None, :]  # (B, 1, 1, 1 + L)
        return keys, values, keep

    def step(
        self,
        sample: torch.Tensor,
        steps: torch.Tensor,
        keys: list[torch.Tensor],
        values: list[torch.Tensor],
        keep: torch.Tensor,
        step_keys: list[torch.Tensor],
        step_values: list[torch.Tensor],
    ) -> torch.Tensor:
        """noisy actions (B, T_p, J), steps (B,), the chunk's memory keys/values and the step token's
        (``step_kv``) -> (B, T_p, J)."""
        tr = self.transformer
        x = tr.action_proj(sample) + tr.action_position  # (B, T_p, d); dropout is off in eval
        layers = zip(self.layers, keys, values, step_keys, step_values, self.self_qkv, self.cross_qkv, strict=True)
        for layer, k_mem, v_mem, k_step, v_step, self_w, cross_w in layers:
            h = layer.norm1(x)
            q, k, v = (self._heads(F.linear(h, *w)) for w in self_w)
            a = F.scaled_dot_product_attention(q, k, v)
            x = x + F.linear(self._merge(a), layer.self_attn.out_proj.weight, layer.self_attn.out_proj.bias)

            h = layer.norm2(x)
            q = self._heads(F.linear(h, *cross_w[0]))
            k = torch.cat([k_step.to(q.dtype), k_mem.to(q.dtype)], dim=2)
            v = torch.cat([v_step.to(q.dtype), v_mem.to(q.dtype)], dim=2)
            a = F.scaled_dot_product_attention(q, k, v, attn_mask=keep)
            out = layer.multihead_attn.out_proj
            x = x + F.linear(self._merge(a), out.weight, out.bias)

            x = x + layer.linear2(F.gelu(layer.linear1(layer.norm3(x))))
        return tr.head(tr.final_norm(x))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, d) -> (B, H, L, d / H)."""
        B, L, d = x.shape
        return x.view(B, L, self.n_heads, d // self.n_heads).transpose(1, 2)

    @staticmethod
    def _merge(x: torch.Tensor) -> torch.Tensor:
        B, H, L, dh = x.shape
        return x.transpose(1, 2).reshape(B, L, H * dh)


def _split_in_proj(attn: nn.MultiheadAttention, dtype: torch.dtype | None = None):
    """The packed in-projection as ((Wq, bq), (Wk, bk), (Wv, bv)), cast to ``dtype`` when given."""
    w = attn.in_proj_weight.detach().chunk(3)
    b = attn.in_proj_bias.detach().chunk(3) if attn.in_proj_bias is not None else (None, None, None)
    if dtype is not None:
        w = [x.to(dtype) for x in w]
        b = [x if x is None else x.to(dtype) for x in b]
    return tuple(zip(w, b))


def _check_layer(layer: nn.Module) -> None:
    ok = (
        isinstance(layer, nn.TransformerDecoderLayer)
        and layer.norm_first
        and layer.activation is F.gelu
        and not layer.training
        and layer.self_attn.batch_first
        and layer.self_attn._qkv_same_embed_dim
        and layer.multihead_attn._qkv_same_embed_dim
        and layer.self_attn.bias_k is None
        and layer.multihead_attn.bias_k is None
    )
    if not ok:
        raise TypeError(
            "CachedKVDenoiser reads pre-norm, GELU, batch-first nn.TransformerDecoderLayer in eval mode "
            f"(what DiffusionTransformer builds); got {layer!r} (training={layer.training}). "
            "Use the engine's exact mode for other decoders."
        )
