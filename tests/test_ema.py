"""The EMA covers only what trains, and gives the same averages and checkpoint keys as Lightning's
whole-model EMA."""

from __future__ import annotations

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from panoptes.training.ema import TrainableAverage, averaged_names, ema_decay


class Toy(nn.Module):
    """A frozen encoder with batch-norm statistics, a trainable head, and a parameter-free buffer holder."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4)).eval()
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        self.head = nn.Linear(4, 2)
        self.stats = nn.Module()
        self.stats.register_buffer("lo", torch.zeros(2))
        self.stats.register_buffer("constant", torch.ones(1), persistent=False)


def test_only_trainable_tensors_are_averaged():
    params, buffers = averaged_names(Toy())
    assert params == ["head.weight", "head.bias"]
    assert buffers == ["stats.lo"]  # not the frozen encoder's BN statistics, not non-persistent buffers


def test_trainable_average_matches_the_whole_model_average():
    torch.manual_seed(0)
    model = Toy()
    power, max_decay = 0.75, 0.9999

    def avg_fn(averaged, current, n):
        d = ema_decay(int(n), power, max_decay)
        return averaged * d + current * (1.0 - d)

    whole = AveragedModel(model, avg_fn=avg_fn, use_buffers=True)
    ours = TrainableAverage(model, power, max_decay)
    for _ in range(5):
        with torch.no_grad():
            model.head.weight.add_(torch.randn_like(model.head.weight))
            model.stats.lo.add_(1.0)
        whole.update_parameters(model)
        ours.update_parameters(model)
    ours_state, whole_state = ours.state_dict(), whole.state_dict()
    assert set(ours_state) == set(whole_state)  # every key, so the checkpoint format does not change
    for key, value in whole_state.items():
        torch.testing.assert_close(ours_state[key], value, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(ours_state["module.head.weight"], model.head.weight)  # really an average
    # Nothing of the frozen encoder is held twice.
    assert not any(name.startswith("encoder.") for name in ours.average)


def test_swap_and_copy_touch_only_the_averaged_tensors():
    model = Toy()
    ema = TrainableAverage(model, 0.75, 0.9999)
    ema.update_parameters(model)
    with torch.no_grad():
        model.head.weight.fill_(3.0)
    ema.update_parameters(model)
    averaged = ema.average["head.weight"].clone()
    frozen = model.encoder[0].weight.clone()
    ema.swap()
    assert torch.equal(model.head.weight, averaged) and torch.equal(model.encoder[0].weight, frozen)
    ema.swap()
    assert torch.equal(model.head.weight, torch.full_like(averaged, 3.0))
    ema.copy_to_model()
    assert torch.equal(model.head.weight, averaged)
