"""Observation tokens: what the diffusion transformer cross-attends to.

Per observation step t (of T_o) and camera k (of N), one camera token
``[Linear(image feature) | pose_encoding(pose)]`` (d_model wide; the paper's 384 + 192 + 192), where
the pose is camera k's own pose at step t; one joint token ``Linear(joints_t)``; and, per denoising
step, one diffusion-step token. A learned embedding per observation step (one table for camera tokens,
one for joint tokens) tells the model which step a token is from. There is deliberately *no* per-camera
index embedding: camera identity comes from the pose encoding alone, so the model cannot learn "slot 7
is the left head camera" and break when poses say otherwise (the paper's claim, and the pose test).

Memory layout (B, 1 + T_o + T_o * N, d_model): [diffusion step | joints t=0..T_o-1 | cameras (t, k)
row-major]; the paper's whole-body policy has 1 + 2 + 42 = 45 tokens.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalEmbedding(nn.Module):
    """(B,) integer steps -> (B, dim) sin/cos features (Transformer positional encoding)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"sinusoidal embedding width must be even, got {dim}")
        self.dim = dim

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=steps.device) / max(half - 1, 1))
        angles = steps.float()[:, None] * freqs[None]  # (B, half)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class DiffusionStepToken(nn.Module):
    """(B,) denoising steps -> (B, 1, d_model): sinusoidal features through a small MLP."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            SinusoidalEmbedding(d_model), nn.Linear(d_model, d_model), nn.Mish(), nn.Linear(d_model, d_model)
        )

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        return self.embed(steps).unsqueeze(1)


class ObservationTokens(nn.Module):
    """Camera and joint tokens with their key-padding mask (the diffusion-step token is added per step)."""

    def __init__(self, *, feature_dim: int, n_joints: int, T_o: int, d_model: int, pose_encoding: nn.Module) -> None:
        super().__init__()
        self.T_o = T_o
        self.pose_encoding = pose_encoding
        self.image_proj = nn.Linear(feature_dim, d_model - pose_encoding.width)
        self.joint_proj = nn.Linear(n_joints, d_model)
        self.camera_step_embedding = nn.Parameter(torch.zeros(T_o, d_model))
        self.joint_step_embedding = nn.Parameter(torch.zeros(T_o, d_model))

    def camera_tokens(self, features: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """features (B, T_o, N, F), normalised poses (B, T_o, N, 9) of the same cameras in the same order
        -> (B, T_o, N, d_model). Token [b, t, k] depends on camera k's image and pose at step t only."""
        if features.shape[:3] != poses.shape[:3]:
            raise ValueError(f"features {tuple(features.shape)} and poses {tuple(poses.shape)} disagree on (B, T_o, N)")
        tokens = torch.cat([self.image_proj(features), self.pose_encoding(poses)], dim=-1)
        return tokens + self.camera_step_embedding[None, :, None]

    def joint_tokens(self, joints: torch.Tensor) -> torch.Tensor:
        """normalised joints (B, T_o, J) -> (B, T_o, d_model)."""
        return self.joint_proj(joints) + self.joint_step_embedding[None]

    def forward(
        self, features: torch.Tensor, poses: torch.Tensor, joints: torch.Tensor, camera_valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> tokens (B, T_o + T_o * N, d_model), key_padding_mask (B, T_o + T_o * N), True = ignore."""
        B, T, N = features.shape[:3]
        if T != self.T_o or joints.shape[:2] != (B, T) or camera_valid.shape != (B, T, N):
            raise ValueError(
                f"expected T_o={self.T_o} steps with matching shapes; got features {tuple(features.shape)}, "
                f"joints {tuple(joints.shape)}, camera_valid {tuple(camera_valid.shape)}"
            )
        # An invalid camera's feature may be anything (a frozen frame, NaN): zero it so a masked key
        # cannot leak NaN through the attention weights' 0 * NaN.
        features = features.masked_fill(~camera_valid[..., None], 0.0)
        cameras = self.camera_tokens(features, poses).flatten(1, 2)  # (B, T_o * N, d)
        tokens = torch.cat([self.joint_tokens(joints), cameras], dim=1)
        mask = torch.cat([camera_valid.new_zeros(B, T), ~camera_valid.flatten(1)], dim=1)
        return tokens, mask
