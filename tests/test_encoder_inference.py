"""The frozen convnet's inference copy: batch norms folded, channels-last, same features."""

from __future__ import annotations

import torch
from torch import nn

from panoptes.config import EncoderConfig
from panoptes.encoders import RANDOM_WEIGHTS, build_encoder
from panoptes.encoders.inference import fold_batch_norms, inference_copy


def _lite0(frozen: bool = True):
    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig(name="efficientnet-lite0", weights=RANDOM_WEIGHTS, input_size=64, frozen=frozen))
    # random init leaves every batch norm an identity map: give them statistics worth folding
    with torch.no_grad():
        for m in enc.backbone.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return enc


def test_folding_removes_every_norm_of_lite0_and_keeps_its_features():
    enc = _lite0()
    fast = inference_copy(enc.backbone, 64)
    assert fast is not None
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())  # all 49 folded
    assert any(isinstance(m, nn.BatchNorm2d) for m in enc.backbone.modules())  # the module itself untouched
    x = torch.randn(5, 3, 64, 64)
    with torch.no_grad():
        want, got = enc.backbone(x), enc(x)
    assert torch.allclose(got, want, atol=1e-4 * float(want.abs().max()))


def test_the_copy_follows_a_load_and_leaves_the_state_dict_alone():
    enc = _lite0()
    keys = sorted(enc.state_dict())
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        before = enc(x)
        other = _lite0().state_dict()
        other = {k: v * 1.1 if k.endswith("running_var") else v for k, v in other.items()}
        enc.load_state_dict(other)
        after, want = enc(x), enc.backbone(x)
    assert sorted(enc.state_dict()) == keys  # the copy is no submodule: checkpoints are unchanged
    assert not torch.allclose(after, before)  # rebuilt for the new statistics ...
    assert torch.allclose(after, want, atol=1e-4 * float(want.abs().max()))  # ... and right for them


def test_an_unfrozen_encoder_trains_through_its_own_norms():
    enc = _lite0(frozen=False).train()
    enc(torch.randn(2, 3, 64, 64)).sum().backward()
    assert all(p.grad is not None for p in enc.backbone.parameters() if p.requires_grad)
    assert "_fast" not in enc.__dict__


def test_a_norm_that_follows_no_convolution_is_left_alone():
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.BatchNorm2d(4)).eval()
    assert fold_batch_norms(net) == 0
    assert inference_copy(net, 16) is None
