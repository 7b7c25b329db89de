"""Training windows from each episode's step stream, split exactly once over ranks and workers.

What a window holds and which slot yields which windows is the epoch plan (``panoptes.data.plan``).
This module reads and yields them: a worker reads only the shards its plan's segments touch, decodes
only the steps its windows observe, and mixes its windows in a shuffle buffer seeded with
``(seed, epoch, rank, worker)``.

Every window of the epoch is therefore yielded exactly once over all (rank, worker) slots, and each
batch is collated inside the worker, straight into shared memory (``batch_size=None`` in the loader:
one IPC per batch, no copy). Steps are read and decoded ``decode_batch`` at a time; each frame is
decoded once per epoch. Decoded frames held per worker: at most ``T_o x shuffle_buffer + T_p +
decode_batch`` steps of ``N_cam x H x W x 3`` bytes (windows share their frames).

Corrupt data (``data.skip_corrupt``): a window that needs an unusable step (for its observations: meta
and images; for its actions: meta) is dropped, never padded over. Counts (``panoptes.data.corruption``,
plus the windows dropped and repeated) are per slot and attached to each batch under ``LOADER_STATS``;
``WindowLoader`` sums them into ``.stats`` at the end of the epoch and logs them. Each corrupt step is
counted once over all slots: by the slot whose windows start on it (the last segment of an episode also
owns the tail steps past ``t_max``). Under DDP a slot short of windows fills its batches with usable
windows of the episodes that follow its range (so those are seen twice; ``repeated_windows``) to keep
every rank's batch count, and logs a warning.
"""

from __future__ import annotations

import base64
import errno
import logging
import pickle
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from itertools import islice
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from panoptes.data.corruption import CorruptionCounts
from panoptes.data.plan import Segment, SlotPlan, WindowSpec, batches_per_rank, check_plan, owned_steps, plan_slot
from panoptes.data.reader import EpisodeSource, iter_step_chunks
from panoptes.errors import UserError
from panoptes.keys import ACTION, CAMERA_VALID, EPISODE, IMAGES, JOINTS, LOADER_STATS, Batch, T

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Window:
    episode: int
    t: int
    obs: Sequence[np.ndarray] | np.ndarray  # T_o entries: (N_cam, H, W, 3) uint8 images or (N_cam, F) features
    camera_valid: np.ndarray  # (T_o, N_cam) bool
    joints: np.ndarray  # (T_o, J)
    action: np.ndarray  # (T_p, J)


@dataclass(kw_only=True)
class LoaderStats(CorruptionCounts):
    """One epoch's counts (per slot in the workers, summed by WindowLoader): the corrupt data met, and
    what it did to the windows."""

    windows: int = 0  # windows yielded (repeats excluded)
    dropped_windows: int = 0  # windows that needed an unusable step
    repeated_windows: int = 0  # DDP: windows repeated to keep every rank's batch count

    @property
    def corrupt(self) -> bool:
        return super().corrupt or bool(self.dropped_windows)


def shuffle_buffer(items: Iterable[Any], size: int, rng: np.random.Generator) -> Iterator[Any]:
    """Fill a buffer of ``size``, then yield a random element for every new one; drain in random order."""
    buf: list[Any] = []
    for x in items:
        if len(buf) < size:
            buf.append(x)
            continue
        i = int(rng.integers(size))
        yield buf[i]
        buf[i] = x
    rng.shuffle(buf)
    yield from buf


class PlannedWindows(IterableDataset):
    """Base of the window datasets: plans the epoch per (rank, worker) slot, batches and collates.

    Subclasses implement ``slot_windows(plan, rng, stats)``, yielding the plan's windows. Yields dicts
    ``{obs_key, camera_valid, joints, action, episode, t, _stats}``: a ``panoptes.keys.ImageBatch`` or
    ``FeatureBatch`` (contracts.md plus the window identity: ``episode`` indexes the dataset's episodes,
    ``t`` the window's step) with the slot's counts under ``LOADER_STATS``.
    """

    obs_key = IMAGES
    stream_shuffle = True  # windows arrive in episode order: mix them in a shuffle buffer

    def __init__(
        self,
        *,
        windows_per_episode: Sequence[int],
        spec: WindowSpec,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle_buffer: int = 0,
    ) -> None:
        super().__init__()
        self.windows_per_episode = [int(n) for n in windows_per_episode]
        self.spec = spec
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.shuffle_buffer = int(shuffle_buffer)
        self.epoch = 0
        check_plan(self.n_windows, world_size=self.world_size, batch_size=self.batch_size)

    @property
    def n_windows(self) -> int:
        return sum(self.windows_per_episode)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:  # batches of this rank (the same on every rank)
        return batches_per_rank(self.n_windows, self.world_size, self.batch_size)

    def plan(self, worker: int = 0, num_workers: int = 1) -> SlotPlan:
        return plan_slot(
            self.windows_per_episode,
            batch_size=self.batch_size,
            rank=self.rank,
            world_size=self.world_size,
            worker=worker,
            num_workers=num_workers,
            seed=self.seed,
            epoch=self.epoch,
            shuffle=self.shuffle,
        )

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        if info is None:
            return self.iter_slot(self.plan(0, 1))
        return _in_worker(self.iter_slot(self.plan(info.id, info.num_workers)))

    def slot_windows(self, plan: SlotPlan, rng: np.random.Generator, stats: LoaderStats) -> Iterator[Window]:
        raise NotImplementedError

    def iter_slot(self, plan: SlotPlan) -> Iterator[dict[str, Any]]:
        """The batches of one slot (what a worker yields); usable directly to simulate slots."""
        stats = LoaderStats()
        rng = np.random.default_rng([self.seed, plan.epoch, plan.rank, plan.worker])
        windows = self.slot_windows(plan, rng, stats)
        if self.shuffle and self.stream_shuffle and self.shuffle_buffer > 1:
            windows = shuffle_buffer(windows, self.shuffle_buffer, rng)
        it = iter(windows)
        fallback: Iterator[Window] | None = None
        n_batches = len(plan.batch_sizes)
        for b, size in enumerate(plan.batch_sizes):
            batch = list(islice(it, size))
            if b == n_batches - 1 and any(True for _ in it):  # drained, so the last batch's stats are final
                raise RuntimeError(f"slot {plan.rank}/{plan.worker} produced more windows than its plan; this is a bug")
            stats.windows += len(batch)
            if len(batch) < size:  # windows were dropped (skip_corrupt)
                if self.world_size == 1:
                    if batch:
                        yield self.collate(batch, stats, plan)
                    return
                fallback = fallback or self._fallback_windows(plan, rng)
                fill = list(islice(fallback, size - len(batch)))
                stats.repeated_windows += len(fill)
                log.warning(
                    "rank %d worker %d: repeating %d window(s) to keep the DDP batch count (corrupt data skipped)",
                    plan.rank,
                    plan.worker,
                    len(fill),
                )
                batch += fill
            yield self.collate(batch, stats, plan)

    def _fallback_windows(self, plan: SlotPlan, rng: np.random.Generator) -> Iterator[Window]:
        """Usable windows from the episodes after this slot's range (wrapping round), endlessly; under DDP
        they stand in for dropped ones so that every rank keeps its batch count."""
        whole = plan_slot(
            self.windows_per_episode, batch_size=self.batch_size, seed=self.seed, epoch=plan.epoch, shuffle=self.shuffle
        ).segments  # every window, in epoch order
        last = plan.segments[-1] if plan.segments else None
        k = next((i + 1 for i, s in enumerate(whole) if last is not None and s.episode == last.episode), 0)
        rotated = SlotPlan(
            rank=plan.rank,
            world_size=1,
            worker=plan.worker,
            num_workers=1,
            epoch=plan.epoch,
            segments=whole[k:] + whole[:k],
            batch_sizes=(),
        )
        while True:
            found = False
            for w in self.slot_windows(rotated, rng, LoaderStats()):  # counted already, by their own slots
                found = True
                yield w
            if not found:
                raise RuntimeError(
                    f"rank {plan.rank} worker {plan.worker}: no usable window in the whole dataset to keep "
                    "the batch count DDP needs; run validate_dataset and fix or remove the shards"
                )

    def collate(self, batch: list[Window], stats: LoaderStats, plan: SlotPlan) -> dict[str, Any]:
        first = np.asarray(batch[0].obs[0])
        shape = (len(batch), self.spec.T_o, *first.shape)  # (B, T_o, N_cam, H, W, 3) or (B, T_o, N_cam, F)
        obs_t = torch.empty(shape, dtype=torch.uint8 if first.dtype == np.uint8 else torch.float32)
        if get_worker_info() is not None:  # fill shared memory directly: the batch then crosses over uncopied
            obs_t.share_memory_()
        obs = obs_t.numpy()
        for b, w in enumerate(batch):
            for i in range(self.spec.T_o):
                obs[b, i] = w.obs[i]
        return {
            self.obs_key: obs_t,
            CAMERA_VALID: torch.from_numpy(np.stack([w.camera_valid for w in batch]).astype(bool)),  # (B, T_o, N_cam)
            JOINTS: torch.from_numpy(np.stack([w.joints for w in batch]).astype(np.float32)),  # (B, T_o, J)
            ACTION: torch.from_numpy(np.stack([w.action for w in batch]).astype(np.float32)),  # (B, T_p, J)
            EPISODE: torch.tensor([w.episode for w in batch], dtype=torch.int64),  # (B,)
            T: torch.tensor([w.t for w in batch], dtype=torch.int64),  # (B,)
            LOADER_STATS: {"slot": (plan.rank, plan.worker), **asdict(stats)},
        }


@dataclass(slots=True)
class _Step:
    meta_ok: bool
    images_ok: bool
    images: np.ndarray | None  # (N_cam, H, W, 3)
    joints: np.ndarray  # (J,)
    action: np.ndarray  # (J,)
    camera_valid: np.ndarray  # (N_cam,)


class ImageWindows(PlannedWindows):
    """Windows of decoded images, streamed from the shards (one shard = one episode)."""

    obs_key = IMAGES

    def __init__(
        self,
        *,
        sources: Sequence[EpisodeSource],
        cameras: Sequence[str],
        spec: WindowSpec,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle_buffer: int = 0,
        decode_batch: int = 8,
        skip_corrupt: bool = False,
        image_hw: tuple[int, int] | None = None,
    ) -> None:
        self.sources = list(sources)
        self.cameras = list(cameras)
        self.decode_batch = int(decode_batch)
        self.skip_corrupt = skip_corrupt
        self.image_hw = image_hw
        super().__init__(
            windows_per_episode=[spec.n_windows(s.length) for s in self.sources],
            spec=spec,
            batch_size=batch_size,
            shuffle=shuffle,
            seed=seed,
            rank=rank,
            world_size=world_size,
            shuffle_buffer=shuffle_buffer,
        )

    def slot_windows(self, plan: SlotPlan, rng: np.random.Generator, stats: LoaderStats) -> Iterator[Window]:
        for seg in plan.segments:
            yield from self._segment_windows(seg, stats)

    def _segment_windows(self, seg: Segment, stats: LoaderStats) -> Iterator[Window]:
        src, spec = self.sources[seg.episode], self.spec
        L = src.length
        first_obs = max(0, seg.t_start - spec.T_o + 1)
        last_obs = seg.t_stop - 1
        last_needed = min(L - 1, seg.t_stop - 1 + spec.T_p - 1)
        own = owned_steps(seg, spec, L)  # the steps whose corruption this slot counts
        steps: dict[int, _Step] = {}
        t = seg.t_start
        chunks = iter_step_chunks(
            src,
            self.cameras,
            decode=lambda i: first_obs <= i <= last_obs,
            stop=last_needed + 1,
            decode_batch=self.decode_batch,
            skip_corrupt=self.skip_corrupt,
            image_hw=self.image_hw,
        )
        for chunk in chunks:
            for i, idx in enumerate(chunk.indices.tolist()):
                if idx in own and chunk.errors[i] is not None:
                    stats.count(idx, chunk.errors[i])
                if idx >= first_obs:
                    steps[idx] = _Step(
                        meta_ok=bool(chunk.meta_ok[i]),
                        images_ok=bool(chunk.images_ok[i]),
                        images=chunk.images[i],
                        joints=chunk.joints[i],
                        action=chunk.action[i],
                        camera_valid=chunk.camera_valid[i],
                    )
            read = int(chunk.indices[-1])
            while t < seg.t_stop and min(L - 1, t + spec.T_p - 1) <= read:
                window = self._window(seg.episode, t, L, steps)
                if window is None:
                    stats.dropped_windows += 1
                else:
                    yield window
                t += 1
                for old in [k for k in steps if k < t - spec.T_o + 1]:
                    del steps[old]

    def _window(self, episode: int, t: int, L: int, steps: dict[int, _Step]) -> Window | None:
        obs_idx, act_idx = self.spec.obs_steps(t, L), self.spec.action_steps(t, L)
        obs = [steps[i] for i in obs_idx]
        act = [steps[i] for i in act_idx]
        if not all(s.meta_ok and s.images_ok and s.images is not None for s in obs) or not all(s.meta_ok for s in act):
            return None
        return Window(
            episode=episode,
            t=t,
            obs=[s.images for s in obs],
            camera_valid=np.stack([s.camera_valid for s in obs]),
            joints=np.stack([s.joints for s in obs]),
            action=np.stack([s.action for s in act]),
        )


class WindowLoader(DataLoader):
    """DataLoader over a PlannedWindows dataset.

    Batches come collated from the dataset (``batch_size=None``). Before the workers start, the
    dataset gets the epoch: ``set_epoch(e)`` if called, else ``epoch_fn()`` (the DataModule passes the
    trainer's epoch), else the number of previous iterations. Workers are not persistent, so every
    epoch's workers see that epoch. The workers' counts are summed into ``stats`` when the epoch ends
    (and logged when anything was corrupt); the ``_stats`` entry is removed from the batches.
    """

    def __init__(
        self,
        dataset: PlannedWindows,
        *,
        num_workers: int = 0,
        pin_memory: bool = False,
        epoch_fn: Callable[[], int] | None = None,
        name: str = "train",
        batches_done_fn: Callable[[], int] | None = None,
    ) -> None:
        super().__init__(
            dataset, batch_size=None, num_workers=num_workers, pin_memory=pin_memory, persistent_workers=False
        )
        self._epoch_fn = epoch_fn
        self._batches_done_fn = batches_done_fn
        self._resume_at: tuple[int, int] | None = None  # (epoch, batches already trained on)
        self._next_epoch: int | None = None
        self._iterations = 0
        self.name = name
        self.stats = LoaderStats()
        self.last_epoch: int | None = None

    def set_epoch(self, epoch: int) -> None:
        self._next_epoch = int(epoch)

    def __iter__(self) -> Iterator[Batch]:
        if self._next_epoch is not None:
            epoch = self._next_epoch
        elif self._epoch_fn is not None:
            epoch = int(self._epoch_fn())
        else:
            epoch = self._iterations
        self._next_epoch, self._iterations, self.last_epoch = None, epoch + 1, epoch
        self.dataset.set_epoch(epoch)
        skip = self._resume_at[1] if self._resume_at and self._resume_at[0] == epoch else 0
        self._resume_at = None
        return self._batches(self._start_workers(), epoch, skip)

    def _start_workers(self) -> Iterator[dict[str, Any]]:
        """``DataLoader.__iter__``; a /dev/shm too full for the workers' queues and semaphores says so.
        The half-built iterator is freed before the error is raised, with the hook that would report
        its ``__del__`` failing on what it never built silenced, so the error ends the output."""
        hook, sys.unraisablehook = sys.unraisablehook, lambda unraisable: None
        try:
            try:
                return super().__iter__()
            except OSError as e:
                if self.num_workers == 0 or e.errno != errno.ENOSPC:
                    raise
            # here the OSError and its frames (holding the half-built iterator) are gone
        finally:
            sys.unraisablehook = hook
        raise shm_exhausted()

    # Resuming mid-epoch: Lightning saves and restores loaders that have these two methods. The epoch
    # plan depends only on (seed, epoch), so a resumed epoch replays it and drops the batches already
    # trained on (decoded, not used: the plan's shuffle buffer needs them to stay the same).
    def state_dict(self) -> dict[str, int]:
        if self._batches_done_fn is None or self.last_epoch is None:
            return {}
        return {"epoch": self.last_epoch, "batches_done": int(self._batches_done_fn())}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if state:
            self._resume_at = (int(state["epoch"]), int(state["batches_done"]))

    def _batches(self, it: Iterator[dict[str, Any]], epoch: int, skip: int = 0) -> Iterator[Batch]:
        per_slot: dict[Any, dict[str, Any]] = {}
        try:
            for i, batch in enumerate(_from_workers(it)):
                s = batch.pop(LOADER_STATS, None)
                if s is not None:
                    per_slot[tuple(s.pop("slot"))] = s
                if i < skip:
                    continue
                yield batch
        finally:
            self.stats = LoaderStats.total(per_slot.values())
            if self.stats.corrupt:
                log.warning(
                    "%s epoch %d: skipped %d corrupt sample(s) and %d corrupt shard(s) (%d step(s) lost), dropped %d "
                    "window(s), repeated %d; first: %s",
                    self.name,
                    epoch,
                    self.stats.corrupt_samples,
                    self.stats.corrupt_shards,
                    self.stats.missing_steps,
                    self.stats.dropped_windows,
                    self.stats.repeated_windows,
                    self.stats.examples[:3],
                )


# ---- errors raised inside a loader worker ----------------------------------------------------------------
# torch re-raises a worker's exception in the parent as ``type(e)(text)`` (``text``: the worker's whole
# formatted traceback), or as a RuntimeError when that constructor does not fit. A ``UserError`` (a
# corrupt sample, say) must reach the person as itself, in one or two lines: the worker sends it
# pickled inside the text of a ``WorkerUserError`` and the parent raises the original again.

_RELAY = "panoptes-user-error:"
SHM_HINT = (
    "set data.num_workers=0, or give the machine a larger /dev/shm (docker run --shm-size=8g, or "
    "mount -o remount,size=8G /dev/shm)"
)


class WorkerUserError(RuntimeError):
    """A loader worker's ``UserError`` on its way to the parent (``_from_workers`` unwraps it)."""


def _in_worker(batches: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    try:
        yield from batches
    except UserError as e:
        payload = base64.b64encode(pickle.dumps(e)).decode("ascii")
        raise WorkerUserError(f"{_RELAY}{payload}:{_RELAY}") from None


def _from_workers(batches: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """``batches`` with a worker's ``UserError`` raised as itself, and a worker that ran out of shared
    memory reported as something the user can fix."""
    try:
        yield from batches
    except WorkerUserError as e:
        text = str(e)
        start = text.find(_RELAY)
        end = text.find(":" + _RELAY, start + len(_RELAY))
        if start < 0 or end < 0:
            raise
        raise pickle.loads(base64.b64decode(text[start + len(_RELAY) : end])) from None
    except RuntimeError as e:
        if not is_shm_exhausted(e):
            raise
        raise shm_exhausted() from None


def shm_exhausted() -> UserError:
    return UserError(f"the data loader's workers ran out of shared memory (/dev/shm{_shm_free()})", hint=SHM_HINT)


def is_shm_exhausted(error: BaseException) -> bool:
    text = str(error)
    return ("shared memory" in text and ("out of" in text or "limit" in text)) or (
        "No space left on device" in text and ("/torch_" in text or "shm" in text)
    )


def _shm_free() -> str:
    import shutil

    try:
        usage = shutil.disk_usage("/dev/shm")
    except OSError:
        return ""
    return f": {usage.free / 2**20:.0f} MiB free of {usage.total / 2**20:.0f} MiB"
