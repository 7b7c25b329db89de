"""The epoch plan: which windows of which episodes each (rank, worker) slot yields, from lengths alone.

Pure arithmetic on episode lengths (no dataset, no I/O), so every rank and worker derives the same plan
without talking to the others; ``panoptes.data.windows`` reads and batches what the plan names.

**A window** at step ``t`` of an episode of length ``L`` holds the ``T_o`` observations
``o_{t-T_o+1} .. o_t`` (images, camera_valid, joints) and the ``T_p`` actions ``a_t .. a_{t+T_p-1}``
(contracts.md; Diffusion Policy's convention). Indices outside the episode are clamped: observations
before step 0 repeat step 0, actions after step ``L-1`` repeat ``a_{L-1}``.

**Which t are sampled**: ``t = 0, 1, ..., t_max`` with
``t_max = max(0, min(L - 1, L - T_p + pad_after))``; ``pad_after`` (default ``T_a - 1``, Diffusion
Policy's ``pad_after``) is the most action steps a window may pad at the episode's end. So every
window starts on a real step, at most ``T_o - 1`` observations are padded at the start, at most
``pad_after`` actions at the end, and an episode shorter than ``T_p - pad_after`` still gives one
window (t = 0). ``WindowSpec.n_windows(L) = t_max + 1``.

**The epoch plan** (``plan_slot``):

1. The episodes are permuted by a generator seeded with ``(seed, epoch)`` (identity when not
   shuffling) and their windows laid end to end: ``N`` windows, numbered ``0 .. N-1``.
2. Rank ``r`` of ``W`` takes the contiguous range ``[r*N//W, (r+1)*N//W)``: the ranges partition the
   numbers, sizes differ by at most one.
3. Every rank makes the same number of batches, ``nb = ceil(ceil(N/W) / B)``, so DDP never waits on a
   rank that ran out. A rank with one window fewer takes it out of its last batch(es) (sizes
   ``B, ..., B, x, 1..``; needs ``floor(N/W) >= nb``, i.e. ``B >= 2`` when ``W`` does not divide ``N``).
4. Worker ``k`` of ``K`` takes the rank's batches ``[k*nb//K, (k+1)*nb//K)`` and the windows they hold.
5. Windows map back to (episode, t) segments.

Every window of the epoch is therefore in exactly one (rank, worker) slot's plan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class WindowSpec:
    T_o: int
    T_p: int
    pad_after: int  # most padded actions at an episode's end; Diffusion Policy uses T_a - 1

    def __post_init__(self) -> None:
        if self.T_o < 1 or self.T_p < 1:
            raise ValueError(f"T_o and T_p must be >= 1, got T_o={self.T_o}, T_p={self.T_p}")
        if not 0 <= self.pad_after <= self.T_p - 1:
            raise ValueError(f"pad_after must be in [0, T_p - 1 = {self.T_p - 1}], got {self.pad_after}")

    def n_windows(self, length: int) -> int:
        """Windows of an episode of ``length`` steps: t = 0 .. t_max."""
        if length < 1:
            return 0
        return max(0, min(length - 1, length - self.T_p + self.pad_after)) + 1

    def obs_steps(self, t: int, length: int) -> np.ndarray:
        """(T_o,) step indices of the observations of window t (clamped at 0)."""
        return np.clip(np.arange(t - self.T_o + 1, t + 1), 0, length - 1)

    def action_steps(self, t: int, length: int) -> np.ndarray:
        """(T_p,) step indices of the actions of window t (clamped at length - 1)."""
        return np.clip(np.arange(t, t + self.T_p), 0, length - 1)


@dataclass(frozen=True, kw_only=True)
class Segment:
    """Windows ``t_start <= t < t_stop`` of episode ``episode`` (an index into the dataset's episodes)."""

    episode: int
    t_start: int
    t_stop: int


@dataclass(frozen=True, kw_only=True)
class SlotPlan:
    """What one (rank, worker) slot yields in one epoch."""

    rank: int
    world_size: int
    worker: int
    num_workers: int
    epoch: int
    segments: tuple[Segment, ...]
    batch_sizes: tuple[int, ...]

    @property
    def n_windows(self) -> int:
        return sum(self.batch_sizes)


def owned_steps(seg: Segment, spec: WindowSpec, length: int) -> range:
    """The steps whose corruption the slot holding ``seg`` counts: those its windows start on, plus the
    tail past ``t_max`` when ``seg`` ends the episode. Over all slots, every step is owned exactly once."""
    return range(seg.t_start, length if seg.t_stop == spec.n_windows(length) else seg.t_stop)


def batches_per_rank(total_windows: int, world_size: int, batch_size: int) -> int:
    """The batch count every rank yields per epoch."""
    return math.ceil(math.ceil(total_windows / world_size) / batch_size)


def _batch_sizes(n: int, n_batches: int, batch_size: int) -> list[int]:
    """``n`` windows in exactly ``n_batches`` batches of at most ``batch_size``: full batches first."""
    sizes = [batch_size] * n_batches
    excess = n_batches * batch_size - n
    for i in reversed(range(n_batches)):
        take = min(excess, sizes[i] - 1)
        sizes[i] -= take
        excess -= take
    return sizes


def episode_order(n_episodes: int, *, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The epoch's episode order, the same on every rank and worker."""
    if not shuffle:
        return np.arange(n_episodes)
    return np.random.default_rng([seed, epoch]).permutation(n_episodes)


def check_plan(total_windows: int, *, world_size: int, batch_size: int) -> None:
    """Raise when the windows cannot be split into equal batch counts over the ranks."""
    nb = batches_per_rank(total_windows, world_size, batch_size)
    smallest = total_windows // world_size
    if smallest < nb or total_windows == 0:
        raise ValueError(
            f"{total_windows} windows cannot give each of {world_size} rank(s) the same number of batches "
            f"({nb}) with batch_size={batch_size}: the smallest rank has {smallest} windows. Use batch_size >= 2, "
            "more episodes, or fewer ranks"
        )


def plan_slot(
    windows_per_episode: Sequence[int],
    *,
    batch_size: int,
    rank: int = 0,
    world_size: int = 1,
    worker: int = 0,
    num_workers: int = 1,
    seed: int = 0,
    epoch: int = 0,
    shuffle: bool = True,
) -> SlotPlan:
    """The segments and batch sizes of slot (rank, worker) in ``epoch``; see the module docstring."""
    if not (0 <= rank < world_size and 0 <= worker < num_workers):
        raise ValueError(
            f"need 0 <= rank < world_size and 0 <= worker < num_workers, got {rank}/{world_size}, {worker}/{num_workers}"
        )
    counts = np.asarray(windows_per_episode, dtype=np.int64)
    total = int(counts.sum())
    check_plan(total, world_size=world_size, batch_size=batch_size)
    nb = batches_per_rank(total, world_size, batch_size)
    r_lo, r_hi = rank * total // world_size, (rank + 1) * total // world_size
    sizes = _batch_sizes(r_hi - r_lo, nb, batch_size)
    b_lo, b_hi = worker * nb // num_workers, (worker + 1) * nb // num_workers
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    lo, hi = r_lo + int(offsets[b_lo]), r_lo + int(offsets[b_hi])
    order = episode_order(len(counts), seed=seed, epoch=epoch, shuffle=shuffle)
    starts = np.concatenate([[0], np.cumsum(counts[order])])
    segments = []
    for j, e in enumerate(order):
        s, t = max(lo, int(starts[j])), min(hi, int(starts[j + 1]))
        if s < t:
            segments.append(Segment(episode=int(e), t_start=s - int(starts[j]), t_stop=t - int(starts[j])))
    return SlotPlan(
        rank=rank,
        world_size=world_size,
        worker=worker,
        num_workers=num_workers,
        epoch=epoch,
        segments=tuple(segments),
        batch_sizes=tuple(sizes[b_lo:b_hi]),
    )
