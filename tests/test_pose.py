"""Every registered pose encoding: shapes, widths, and that a new one needs no model change."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from panoptes import catalogue
from panoptes.config import experiment_from_dict
from panoptes.pose.encodings import build_pose_encoding
from panoptes.robot import get_robot

WIDTH = 16


@pytest.mark.parametrize("name", catalogue.pose_encodings.names())
def test_every_pose_encoding_maps_poses_to_its_width(name):
    enc = build_pose_encoding(name, WIDTH)
    assert enc.width in (0, WIDTH)
    poses = torch.randn(2, 3, 5, 9, requires_grad=True)
    out = enc(poses)
    assert out.shape == (2, 3, 5, enc.width) and torch.isfinite(out).all()
    if enc.width:
        other = enc(poses.detach() + 0.5)
        assert not torch.allclose(out, other), "the encoding must depend on the pose"
        out.square().sum().backward()
        assert poses.grad is not None and poses.grad.abs().sum() > 0


def test_view_linear_is_the_papers_split():
    enc = build_pose_encoding("view-linear", 384)
    assert (enc.position.in_features, enc.position.out_features) == (3, 192)
    assert (enc.rotation.in_features, enc.rotation.out_features) == (6, 192)
    poses = torch.randn(4, 9)
    moved = poses.clone()
    moved[:, 3:] += 1.0  # a different orientation, same position
    a, b = enc(poses), enc(moved)
    torch.testing.assert_close(a[:, :192], b[:, :192])  # position half untouched
    assert not torch.allclose(a[:, 192:], b[:, 192:])


def test_none_contributes_nothing():
    enc = build_pose_encoding("none", 384)
    assert enc.width == 0 and enc(torch.randn(2, 9)).shape == (2, 0)


def test_a_width_other_than_zero_or_out_dim_is_refused(monkeypatch):
    class Wrong(nn.Module):
        width = 3

    monkeypatch.setattr(catalogue.pose_encodings, "_entries", dict(catalogue.pose_encodings._entries))
    catalogue.pose_encodings.add("wrong-width", lambda out_dim: Wrong())
    with pytest.raises(ValueError, match="width"):
        build_pose_encoding("wrong-width", WIDTH)


def test_a_new_encoding_plugs_in_without_model_changes(monkeypatch):
    """Register an encoding the model has never heard of; the policy builds and uses it."""
    from panoptes.policy.model import WholeBodyPolicy

    class HalfSine(nn.Module):
        def __init__(self, out_dim: int) -> None:
            super().__init__()
            self.width = out_dim
            self.proj = nn.Linear(9, out_dim)

        def forward(self, pose: torch.Tensor) -> torch.Tensor:
            return torch.sin(self.proj(pose))

    monkeypatch.setattr(catalogue.pose_encodings, "_entries", dict(catalogue.pose_encodings._entries))
    catalogue.pose_encodings.add("half-sine", HalfSine)
    cfg = experiment_from_dict(
        {
            "name": "t",
            "encoder": {"name": "tiny-cnn", "weights": "random"},
            "pose": {"name": "half-sine"},
            "observation": {"variant": "neck"},
            "policy": {"n_layers": 1, "d_model": 32, "n_heads": 2, "d_ff": 32, "image_dim": 20},
        }
    )
    policy = WholeBodyPolicy(cfg, get_robot("robopanoptes"))
    assert isinstance(policy.tokens.pose_encoding, HalfSine) and policy.tokens.pose_encoding.width == 12
    assert policy.tokens.image_proj.out_features == 20
    features, poses = torch.randn(1, 2, 4, 32), torch.randn(1, 2, 4, 9)
    assert policy.tokens.camera_tokens(features, poses).shape == (1, 2, 4, 32)
