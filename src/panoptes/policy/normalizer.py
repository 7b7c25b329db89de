"""Min–max normalisation to [-1, 1] per dimension, its statistics stored as buffers.

The statistics travel in the ``state_dict`` (so in checkpoints and the EMA copy). A dimension whose
range is (almost) zero is only centred, not scaled, so it maps to 0 instead of dividing by zero.
Statistics: a ``Range`` (or the plain ``{"min": [...], "max": [...]}``) per key; the policy passes
``NormalizerStats.ranges()`` (``panoptes.data.statistics``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from panoptes.data.statistics import Range

MIN_RANGE = 1e-6  # below this a dimension counts as constant


class MinMaxNormalizer(nn.Module):
    """``normalize(key, x)`` / ``unnormalize(key, x)`` over the last dimension of ``x``."""

    def __init__(self, dims: Mapping[str, int]) -> None:
        super().__init__()
        self.dims = dict(dims)
        for key, n in self.dims.items():
            # NaN until set: a policy that was never given statistics cannot silently run on garbage.
            self.register_buffer(f"{key}_min", torch.full((n,), float("nan")))
            self.register_buffer(f"{key}_max", torch.full((n,), float("nan")))
        self._fitted = False
        self.register_load_state_dict_post_hook(lambda module, _: module._refresh_fitted())

    def set_stats(self, stats: Mapping[str, Range | Mapping[str, object]]) -> None:
        missing = sorted(set(self.dims) - set(stats))
        if missing:
            raise KeyError(f"normaliser statistics lack {missing}; need {sorted(self.dims)} with 'min' and 'max' each")
        for key, n in self.dims.items():
            r = stats[key]
            bounds = (r.min, r.max) if isinstance(r, Range) else (r["min"], r["max"])
            lo, hi = (torch.as_tensor(b, dtype=torch.float32).reshape(-1) for b in bounds)
            if lo.shape != (n,) or hi.shape != (n,):
                raise ValueError(f"stats[{key!r}] min/max must have {n} values, got {lo.numel()} and {hi.numel()}")
            if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()) or (hi < lo).any():
                raise ValueError(
                    f"stats[{key!r}] must be finite with min <= max, got min={lo.tolist()} max={hi.tolist()}"
                )
            getattr(self, f"{key}_min").copy_(lo)
            getattr(self, f"{key}_max").copy_(hi)
        self._fitted = True

    def _refresh_fitted(self) -> None:
        self._fitted = all(bool(torch.isfinite(b).all()) for b in self.buffers())

    def _centre_half_range(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        if not self._fitted:
            raise RuntimeError("normaliser statistics are not set: call policy.set_stats(stats) or load a checkpoint")
        if key not in self.dims:
            raise KeyError(f"no normaliser statistics for {key!r}; have {sorted(self.dims)}")
        lo, hi = getattr(self, f"{key}_min"), getattr(self, f"{key}_max")
        half = (hi - lo) / 2
        return (hi + lo) / 2, torch.where(half < MIN_RANGE / 2, torch.ones_like(half), half)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        centre, half = self._centre_half_range(key)
        return (x - centre) / half

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        centre, half = self._centre_half_range(key)
        return x * half + centre
