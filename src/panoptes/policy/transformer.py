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
"""

from __future__ import annotations

import torch
from torch import nn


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
        layer = nn.TransformerDecoderLayer(
            d_model,
            n_heads,
            dim_feedforward=d_ff,
            dropout=dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, num_layers=n_layers)
        self.final_norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, action_dim)

    def forward(
        self, sample: torch.Tensor, memory: torch.Tensor, memory_key_padding_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """sample (B, T_p, J), memory (B, L, d), mask (B, L) True = ignore -> (B, T_p, J)."""
        if sample.shape[1] != self.horizon:
            raise ValueError(f"expected {self.horizon} action steps, got sample of shape {tuple(sample.shape)}")
        x = self.dropout(self.action_proj(sample) + self.action_position)  # (B, T_p, d)
        x = self.decoder(x, memory, memory_key_padding_mask=memory_key_padding_mask)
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
