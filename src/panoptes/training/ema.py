"""EMA of the weights with the release's warm-up: decay = min(max_decay, 1 - (1 + n)^-power).

Built on Lightning's ``EMAWeightAveraging`` (which swaps the average in for validation, writes it as the
checkpoint's ``state_dict`` and copies it into the model when training ends); only the decay schedule
differs from its fixed-decay default, so that early averages are not dominated by the random init.
"""

from __future__ import annotations

import torch
from lightning.pytorch.callbacks import EMAWeightAveraging
from lightning.pytorch.callbacks.weight_averaging import WeightAveraging


def ema_decay(n_averaged: int, power: float, max_decay: float) -> float:
    return min(max_decay, 1.0 - (1.0 + n_averaged) ** -power)


class PowerEMA(EMAWeightAveraging):
    def __init__(self, *, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.power = power
        self.max_decay = max_decay

        @torch.no_grad()
        def avg_fn(averaged: torch.Tensor, current: torch.Tensor, num_averaged: torch.Tensor) -> torch.Tensor:
            d = ema_decay(int(num_averaged), power, max_decay)
            return averaged * d + current * (1.0 - d)

        WeightAveraging.__init__(self, use_buffers=True, avg_fn=avg_fn)
        self.update_every_n_steps = 1
        self.update_starting_at_step = None
        self.update_starting_at_epoch = None
