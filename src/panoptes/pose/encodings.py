"""Camera-pose encodings: registry ``panoptes.catalogue.pose_encodings``.

An entry is a factory ``(out_dim: int) -> nn.Module`` whose module maps normalised camera poses
(..., 9) = position (3) + 6-D rotation (column-major, ``panoptes.robot.kinematics``) to (..., width)
and says its ``width`` (an attribute): ``out_dim`` for a real encoding, or 0 for one that contributes
nothing. The camera token is ``[image projection | pose encoding]``, d_model wide either way; the image
projection takes whatever the pose encoding leaves, so a new encoding needs no change to the model.

- ``view-linear``: the paper's view-dependent positional encoding, position Linear(3 -> out_dim/2) and
  rotation Linear(6 -> out_dim/2), concatenated (192 + 192 in the paper).
- ``view-fourier``: the same with NeRF-style sin/cos features of the (normalised) position, for a
  sharper sense of where a camera is.
- ``none``: the "w/o camera pose" ablation. It contributes width 0, so the image projection widens to
  d_model: the same tokens and token width, the same cameras, only the pose information is gone.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from panoptes.catalogue import pose_encodings
from panoptes.robot.kinematics import POSE_DIM


def _check_width(out_dim: int, minimum: int, name: str) -> None:
    if out_dim < minimum:
        raise ValueError(f"pose encoding {name!r} needs out_dim >= {minimum} (d_model - image_dim), got {out_dim}")


class ViewLinearPoseEncoding(nn.Module):
    """(..., 9) -> (..., width): [Linear(position) | Linear(6-D rotation)]."""

    def __init__(self, out_dim: int) -> None:
        super().__init__()
        _check_width(out_dim, 2, "view-linear")
        self.width = out_dim
        self.position = nn.Linear(3, out_dim // 2)
        self.rotation = nn.Linear(6, out_dim - out_dim // 2)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.position(pose[..., :3]), self.rotation(pose[..., 3:POSE_DIM])], dim=-1)


class ViewFourierPoseEncoding(nn.Module):
    """(..., 9) -> (..., width): [Linear(position, sin/cos(2^k pi position)) | Linear(6-D rotation)]."""

    def __init__(self, out_dim: int, n_frequencies: int = 6) -> None:
        super().__init__()
        _check_width(out_dim, 2, "view-fourier")
        self.width = out_dim
        self.register_buffer("frequencies", math.pi * 2.0 ** torch.arange(n_frequencies), persistent=False)
        self.position = nn.Linear(3 + 2 * 3 * n_frequencies, out_dim // 2)
        self.rotation = nn.Linear(6, out_dim - out_dim // 2)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        p = pose[..., :3]
        angles = (p[..., :, None] * self.frequencies).flatten(-2)  # (..., 3 * n_frequencies)
        features = torch.cat([p, angles.sin(), angles.cos()], dim=-1)
        return torch.cat([self.position(features), self.rotation(pose[..., 3:POSE_DIM])], dim=-1)


class NoPoseEncoding(nn.Module):
    """Contributes nothing: (..., 9) -> (..., 0)."""

    width = 0

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return pose.new_zeros(*pose.shape[:-1], 0)


@pose_encodings.register("view-linear")
def view_linear(out_dim: int) -> nn.Module:
    return ViewLinearPoseEncoding(out_dim)


@pose_encodings.register("view-fourier")
def view_fourier(out_dim: int) -> nn.Module:
    return ViewFourierPoseEncoding(out_dim)


@pose_encodings.register("none")
def no_pose(out_dim: int) -> nn.Module:
    return NoPoseEncoding()


def build_pose_encoding(name: str, out_dim: int) -> nn.Module:
    """The registered encoding, checked: it declares a ``width`` of 0 or ``out_dim``."""
    module = pose_encodings.get(name)(out_dim)
    width = getattr(module, "width", None)
    if width not in (0, out_dim):
        raise ValueError(f"pose encoding {name!r} must set .width to 0 or out_dim={out_dim}, got {width!r}")
    return module
