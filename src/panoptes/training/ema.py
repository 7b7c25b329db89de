"""EMA of the weights with the release's warm-up: decay = min(max_decay, 1 - (1 + n)^-power).

Built on Lightning's ``EMAWeightAveraging`` (which swaps the average in for validation, writes it as the
checkpoint's ``state_dict`` and copies it into the model when training ends); the decay schedule
differs from its fixed-decay default, so that early averages are not dominated by the random init.

**Only what trains is averaged.** Lightning's callback deep-copies the whole module into an
``AveragedModel`` and averages every tensor at every step, the frozen encoder included (86 M
parameters for CLIP, which never change). Here (``trainable_only=True``, the default) the average holds
the parameters with ``requires_grad`` and the buffers of the modules that train (or own no parameters,
such as the normaliser); the frozen modules' tensors are identical in the model and in its average, so
they are read from the model whenever the average is needed: the checkpoint's ``state_dict`` still
holds every key (``policy.`` prefix, what ``load_policy`` expects), with the EMA values for the
trainable ones. The update is one fused ``torch._foreach_lerp_`` over the averaged tensors.
``trainable_only=False`` is Lightning's whole-model behaviour, kept for the train benchmark's
before/after figure.
"""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch.callbacks import EMAWeightAveraging
from lightning.pytorch.callbacks.weight_averaging import WeightAveraging
from torch import nn

AVERAGE_PREFIX = "module."  # the key prefix of Lightning's AveragedModel state, kept for its checkpoint hooks


def ema_decay(n_averaged: int, power: float, max_decay: float) -> float:
    return min(max_decay, 1.0 - (1.0 + n_averaged) ** -power)


def averaged_names(model: nn.Module) -> tuple[list[str], list[str]]:
    """(parameter names, buffer names) that the EMA tracks: trainable parameters, and the buffers of
    modules that have a trainable parameter or no parameter at all (frozen modules keep theirs)."""
    params = [name for name, p in model.named_parameters() if p.requires_grad]
    buffers = []
    for module_name, module in model.named_modules():
        own = list(module.parameters(recurse=False))
        if own and not any(p.requires_grad for p in own):
            continue  # a frozen module: its buffers (BN statistics of an eval-mode encoder) do not move
        prefix = f"{module_name}." if module_name else ""
        skip = module._non_persistent_buffers_set  # not in the state dict: constants rebuilt at init
        buffers += [prefix + n for n, b in module._buffers.items() if b is not None and n not in skip]
    return params, buffers


class TrainableAverage(nn.Module):
    """The EMA of a model's trainable tensors: the slice of ``AveragedModel`` the callback uses
    (``update_parameters``, ``state_dict`` with ``module.`` keys plus ``n_averaged``, ``load_state_dict``)."""

    def __init__(self, model: nn.Module, power: float, max_decay: float) -> None:
        super().__init__()
        self.power, self.max_decay = power, max_decay
        self._model = [model]  # in a list: not a submodule, so never copied or saved twice
        params, buffers = averaged_names(model)
        self.names = params + buffers
        live = self._live()
        self.floating = [n for n in self.names if live[n].is_floating_point()]
        self.average = {
            n: live[n].detach().clone() for n in self.names
        }  # re-made where the model is at the first update
        self.register_buffer("n_averaged", torch.tensor(0, dtype=torch.long))

    def _live(self) -> dict[str, torch.Tensor]:
        model = self._model[0]
        return dict(model.named_parameters()) | dict(model.named_buffers())

    @torch.no_grad()
    def update_parameters(self, model: nn.Module) -> None:
        live = self._live()
        n = int(self.n_averaged)
        if n == 0:  # the trainer may have moved the model to its device since setup
            self.average = {name: live[name].detach().clone() for name in self.names}
        else:
            weight = 1.0 - ema_decay(n, self.power, self.max_decay)
            torch._foreach_lerp_(
                [self.average[k] for k in self.floating], [live[k].detach() for k in self.floating], weight
            )
            for name in self.names:  # integer buffers (counters) follow the model
                if name not in self.floating:
                    self.average[name].copy_(live[name].detach())
        self.n_averaged += 1

    def swap(self) -> None:
        """Exchange the averaged and the current values in the model (validation runs on the average)."""
        live = self._live()
        with torch.no_grad():
            for name in self.names:
                tmp = self.average[name].clone()
                self.average[name].copy_(live[name].detach())
                live[name].detach().copy_(tmp)

    def copy_to_model(self) -> None:
        live = self._live()
        with torch.no_grad():
            for name in self.names:
                live[name].detach().copy_(self.average[name])

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, torch.Tensor]:
        """``module.<key>`` for every key of the model's state dict (averages where tracked, the model's
        own tensors where frozen), and ``n_averaged``: the layout of ``AveragedModel.state_dict``."""
        model_state = self._model[0].state_dict()
        out = {AVERAGE_PREFIX + k: self.average.get(k, v) for k, v in model_state.items()}
        out["n_averaged"] = self.n_averaged.clone()
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor], strict: bool = True, assign: bool = False) -> Any:
        with torch.no_grad():
            for name in self.names:
                key = AVERAGE_PREFIX + name
                if key in state:
                    self.average[name].copy_(state[key])
                elif strict:
                    raise KeyError(f"EMA state lacks {key!r}")
            if "n_averaged" in state:
                self.n_averaged.copy_(state["n_averaged"])


class PowerEMA(EMAWeightAveraging):
    def __init__(self, *, power: float = 0.75, max_decay: float = 0.9999, trainable_only: bool = True) -> None:
        self.power = power
        self.max_decay = max_decay
        self.trainable_only = trainable_only

        @torch.no_grad()
        def avg_fn(averaged: torch.Tensor, current: torch.Tensor, num_averaged: torch.Tensor) -> torch.Tensor:
            d = ema_decay(int(num_averaged), power, max_decay)
            return averaged * d + current * (1.0 - d)

        WeightAveraging.__init__(self, use_buffers=True, avg_fn=avg_fn)
        self.update_every_n_steps = 1
        self.update_starting_at_step = None
        self.update_starting_at_epoch = None

    def setup(self, trainer, pl_module, stage: str) -> None:
        if not self.trainable_only:
            return super().setup(trainer, pl_module, stage)
        if stage == "fit":
            self._average_model = TrainableAverage(pl_module, self.power, self.max_decay)

    def _swap_models(self, pl_module) -> None:
        if not self.trainable_only:
            return super()._swap_models(pl_module)
        self._average_model.swap()

    def _copy_average_to_current(self, pl_module) -> None:
        if not self.trainable_only:
            return super()._copy_average_to_current(pl_module)
        self._average_model.copy_to_model()

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        if not self.trainable_only or self._average_model is None:
            return super().on_load_checkpoint(trainer, pl_module, checkpoint)
        average = {AVERAGE_PREFIX + k: v for k, v in checkpoint["state_dict"].items()}
        if "current_model_state" in checkpoint:  # the average was saved as state_dict: resume both
            average |= checkpoint.get("averaging_state", {})
            self._average_model.load_state_dict(average)
            pl_module.load_state_dict(checkpoint["current_model_state"])
        else:
            self._average_model.load_state_dict(average, strict=False)
