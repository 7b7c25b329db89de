"""The time-series diffusion transformer (Chi et al., Diffusion Policy's transformer variant).

Noisy action tokens (Linear(J -> d_model) + a learned position per action step) are the decoder input;
every layer self-attends over the T_p action tokens and cross-attends to the memory tokens (observation
and diffusion-step tokens, with their key-padding mask). Pre-norm layers, no attention masks (the
release's setting). Output: the predicted noise (or sample), (B, T_p, J).

The memory goes into cross-attention as the tokens are, as the paper describes. Diffusion Policy puts
a per-token MLP (Linear-Mish-Linear) on its condition tokens first; measured on a 16-demo overfitting
toy (head camera, 2 layers, d_model 64, 1500 Adam steps at lr 1e-3), that MLP left the sampled-action
mean error at 0.44 rad against 0.14-0.18 rad without it (a residual MLP: 0.31): two small-initialised
layers in series slow the learning of the conditioning a lot. Attention logits already combine a camera's image and pose scores
multiplicatively (softmax of a sum), and values carry the attended cameras' poses.

The layers are ``DecoderLayer``: ``nn.TransformerDecoderLayer(norm_first=True, activation="gelu",
batch_first=True)`` written out, with the same submodules and parameter names (checkpoints, the release
importer and ``state_dict`` keys ``decoder.layers.N.*`` are unchanged), and one more way in: the
cross-attention keys and values of a memory can be computed once (``memory_kv``) and attended to many
times (``forward_cached``). ``forward`` is ``forward_cached`` of ``memory_kv``, so training, the policy's
own sampling and the inference engine's cached-K/V denoiser (``policy.denoiser``) all run the one
implementation; a change to the layer cannot leave the fast path behind.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


class LayerKV(NamedTuple):
    """What a decoder layer's cross-attention attends to: keys and values (B, H, L, d / H) and the
    boolean keep-mask (B, 1, 1, L), True = attend (``scaled_dot_product_attention``'s convention), or
    None when every position is attended."""

    keys: torch.Tensor
    values: torch.Tensor
    keep: torch.Tensor | None


def cat_kv(*parts: LayerKV, keep: torch.Tensor | None = None) -> LayerKV:
    """Memories side by side: the keys, values and keep-masks of ``parts`` joined along the memory
    axis, in order (e.g. the diffusion-step token's in front of the observation memory's). ``keep``: the
    joined keep-mask when the caller has it already (``cat_keep``; a chunk's is the same for every layer
    and step), else it is joined here."""
    keys = torch.cat([p.keys for p in parts], dim=2)
    values = torch.cat([p.values for p in parts], dim=2)
    return LayerKV(keys, values, keep if keep is not None else cat_keep(*parts))


def cat_keep(*parts: LayerKV) -> torch.Tensor | None:
    """The keep-mask of ``parts`` joined (``cat_kv``): None when every position of every part is kept."""
    if all(p.keep is None for p in parts):
        return None
    B = parts[0].keys.shape[0]
    ones = parts[0].keys.new_ones
    return torch.cat(
        [p.keep if p.keep is not None else ones(B, 1, 1, p.keys.shape[2], dtype=torch.bool) for p in parts], -1
    )


class InProjections(NamedTuple):
    """A layer's packed attention in-projections split per use, each (weight, bias): self-attention's
    q, k, v of the input; cross-attention's q of the input and k, v of the memory. Separate products,
    not one packed one: on the bench's CPU the strided q, k, v of a packed product made attention slower."""

    self_q: tuple[torch.Tensor, torch.Tensor | None]
    self_k: tuple[torch.Tensor, torch.Tensor | None]
    self_v: tuple[torch.Tensor, torch.Tensor | None]
    cross_q: tuple[torch.Tensor, torch.Tensor | None]
    cross_k: tuple[torch.Tensor, torch.Tensor | None]
    cross_v: tuple[torch.Tensor, torch.Tensor | None]


class DecoderLayer(nn.Module):
    """Pre-norm, GELU, batch-first transformer decoder layer: ``nn.TransformerDecoderLayer`` with
    ``norm_first=True`` (same submodules, parameters and, in training, dropouts), with the
    cross-attention keys and values of the memory computable once and reusable (``memory_kv``,
    ``forward_cached``). No attention masks on the input; a key-padding mask on the memory."""

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float, layer_norm_eps: float = 1e-5) -> None:
        super().__init__()
        # Built in nn.TransformerDecoderLayer's order: the same random draws for a seed, the same key order.
        self.self_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.multihead_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, d_ff)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(d_ff, d_model)
        self.norm1 = nn.LayerNorm(d_model, eps=layer_norm_eps)
        self.norm2 = nn.LayerNorm(d_model, eps=layer_norm_eps)
        self.norm3 = nn.LayerNorm(d_model, eps=layer_norm_eps)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)
        self.n_heads = n_heads

    def in_projections(self, dtype: torch.dtype | None = None) -> InProjections:
        """The packed in-projections split per use, cast to ``dtype`` when given. Under autocast pass them
        cast once: the splits are not leaf tensors, which autocast would cast again at every call."""
        out = []
        for attn in (self.self_attn, self.multihead_attn):
            b = attn.in_proj_bias.chunk(3) if attn.in_proj_bias is not None else (None, None, None)
            out += zip(attn.in_proj_weight.chunk(3), b, strict=True)
        if dtype is not None:
            out = [(w.detach().to(dtype), None if b is None else b.detach().to(dtype)) for w, b in out]
        return InProjections(*out)

    def memory_kv(
        self,
        memory: torch.Tensor,
        mask: torch.Tensor | None = None,
        projections: InProjections | None = None,
    ) -> LayerKV:
        """memory (B, L, d) and its key-padding mask (B, L), True = ignore -> the cross-attention keys,
        values and keep-mask this layer attends to."""
        proj = projections or self.in_projections()
        keep = None if mask is None else ~mask[:, None, None, :]
        return LayerKV(self._heads(F.linear(memory, *proj.cross_k)), self._heads(F.linear(memory, *proj.cross_v)), keep)

    def forward_cached(self, x: torch.Tensor, kv: LayerKV, projections: InProjections | None = None) -> torch.Tensor:
        """x (B, T, d) attending to precomputed ``kv`` (``memory_kv``, ``cat_kv``) -> (B, T, d)."""
        proj = projections or self.in_projections()
        training = self.training  # the dropouts, as nn.TransformerDecoderLayer's; not called in eval
        h = self.norm1(x)
        q, k, v = (self._heads(F.linear(h, *w)) for w in (proj.self_q, proj.self_k, proj.self_v))
        a = F.scaled_dot_product_attention(q, k, v, dropout_p=self.self_attn.dropout if training else 0.0)
        a = F.linear(self._merge(a), self.self_attn.out_proj.weight, self.self_attn.out_proj.bias)
        x = x + (self.dropout1(a) if training else a)

        h = self.norm2(x)
        q = self._heads(F.linear(h, *proj.cross_q))
        a = F.scaled_dot_product_attention(
            q,
            kv.keys.to(q.dtype),
            kv.values.to(q.dtype),
            attn_mask=kv.keep,
            dropout_p=self.multihead_attn.dropout if training else 0.0,
        )
        a = F.linear(self._merge(a), self.multihead_attn.out_proj.weight, self.multihead_attn.out_proj.bias)
        x = x + (self.dropout2(a) if training else a)

        h = F.gelu(self.linear1(self.norm3(x)))
        h = self.linear2(self.dropout(h) if training else h)
        return x + (self.dropout3(h) if training else h)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, memory_key_padding_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """x (B, T, d), memory (B, L, d), mask (B, L) True = ignore -> (B, T, d)."""
        return self.forward_cached(x, self.memory_kv(memory, memory_key_padding_mask))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, d) -> (B, H, L, d / H)."""
        B, L, d = x.shape
        return x.view(B, L, self.n_heads, d // self.n_heads).transpose(1, 2)

    @staticmethod
    def _merge(x: torch.Tensor) -> torch.Tensor:
        """(B, H, L, d / H) -> (B, L, d)."""
        B, H, L, dh = x.shape
        return x.transpose(1, 2).reshape(B, L, H * dh)


class Decoder(nn.Module):
    """The layers in series (``nn.TransformerDecoder`` without a final norm: the keys ``layers.N.*``)."""

    def __init__(self, layer: DecoderLayer, n_layers: int) -> None:
        super().__init__()
        # Copies of one layer, as nn.TransformerDecoder makes them (the same random draws for a seed).
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(n_layers))

    def memory_kv(
        self,
        memory: torch.Tensor,
        mask: torch.Tensor | None = None,
        projections: list[InProjections] | None = None,
    ) -> list[LayerKV]:
        """Per layer, the cross-attention keys and values of ``memory`` (see ``DecoderLayer.memory_kv``)."""
        proj = projections or [None] * len(self.layers)
        return [layer.memory_kv(memory, mask, p) for layer, p in zip(self.layers, proj, strict=True)]

    def forward_cached(
        self, x: torch.Tensor, kv: list[LayerKV], projections: list[InProjections] | None = None
    ) -> torch.Tensor:
        proj = projections or [None] * len(self.layers)
        for layer, layer_kv, p in zip(self.layers, kv, proj, strict=True):
            x = layer.forward_cached(x, layer_kv, p)
        return x

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, memory_key_padding_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, memory, memory_key_padding_mask)
        return x


class DiffusionTransformer(nn.Module):
    def __init__(
        self,
        *,
        action_dim: int,
        horizon: int,
        d_model: int,
        n_heads: int,
        n_layers: int,
        d_ff: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.horizon = horizon
        self.action_proj = nn.Linear(action_dim, d_model)
        self.action_position = nn.Parameter(torch.zeros(1, horizon, d_model))
        self.dropout = nn.Dropout(dropout)
        self.decoder = Decoder(DecoderLayer(d_model, n_heads, d_ff, dropout), n_layers)
        self.final_norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, action_dim)

    def forward(
        self, sample: torch.Tensor, memory: torch.Tensor, memory_key_padding_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """sample (B, T_p, J), memory (B, L, d), mask (B, L) True = ignore -> (B, T_p, J)."""
        return self.forward_cached(sample, self.decoder.memory_kv(memory, memory_key_padding_mask))

    def forward_cached(
        self, sample: torch.Tensor, kv: list[LayerKV], projections: list[InProjections] | None = None
    ) -> torch.Tensor:
        """``forward`` on each layer's precomputed cross-attention keys and values (``decoder.memory_kv``)."""
        if sample.shape[1] != self.horizon:
            raise ValueError(f"expected {self.horizon} action steps, got sample of shape {tuple(sample.shape)}")
        x = self.action_proj(sample) + self.action_position  # (B, T_p, d)
        if self.training:
            x = self.dropout(x)
        x = self.decoder.forward_cached(x, kv, projections)
        return self.head(self.final_norm(x))


def init_weights(module: nn.Module) -> None:
    """Diffusion Policy's initialisation: N(0, 0.02) for linear and attention weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.MultiheadAttention):
        for name in ("in_proj_weight", "q_proj_weight", "k_proj_weight", "v_proj_weight"):
            if getattr(module, name) is not None:
                nn.init.normal_(getattr(module, name), std=0.02)
        for name in ("in_proj_bias", "bias_k", "bias_v"):
            if getattr(module, name) is not None:
                nn.init.zeros_(getattr(module, name))
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
