"""Training on the frozen-feature cache: windows of cached features instead of decoded images.

``panoptes.data.features`` builds the cache; this module reads it back as a window dataset with the
same epoch plan and batches as the image windows (``panoptes.data.windows``), ``features`` in place of
``images``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from panoptes.data.features import EpisodeFeatures
from panoptes.data.plan import SlotPlan, WindowSpec, owned_steps
from panoptes.data.windows import LoaderStats, PlannedWindows, Window
from panoptes.errors import DataError
from panoptes.keys import ACTION, CACHED_STEP_ARRAYS, CAMERA_VALID, FEATURES, IMAGES_OK, JOINTS, META_OK, CachedSteps


class FeatureWindows(PlannedWindows):
    """Windows of cached features, read from memory-mapped episode files (random access, so a slot's
    windows are fully permuted instead of going through a shuffle buffer)."""

    obs_key = FEATURES
    stream_shuffle = False
    _OPEN_LIMIT = 128  # memory-mapped feature files kept open per process

    def __init__(
        self,
        *,
        episodes: Sequence[EpisodeFeatures],
        spec: WindowSpec,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        use_variants: bool = False,
    ) -> None:
        self.episodes = list(episodes)
        self.use_variants = use_variants
        # The small per-step arrays live in RAM (L x J floats per episode); features stay on disk.
        self._small: list[CachedSteps] = [{n: e.load(n) for n in CACHED_STEP_ARRAYS} for e in self.episodes]
        self._open: OrderedDict[int, np.ndarray] = OrderedDict()
        super().__init__(
            windows_per_episode=[spec.n_windows(e.length) for e in self.episodes],
            spec=spec,
            batch_size=batch_size,
            shuffle=shuffle,
            seed=seed,
            rank=rank,
            world_size=world_size,
        )

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_open"] = OrderedDict()  # memory maps are reopened in each worker
        return state

    def _features(self, e: int) -> np.ndarray:
        if e in self._open:
            self._open.move_to_end(e)
        else:
            try:
                self._open[e] = self.episodes[e].load(FEATURES, mmap=True)  # (L, N, V, F) float16
            except (OSError, ValueError) as error:
                path = self.episodes[e].path / f"{FEATURES}.npy"
                raise DataError(
                    f"{path}: the feature cache file is truncated or damaged ({error})",
                    hint=f"delete {self.episodes[e].path} and train again: the entry is rebuilt",
                ) from None
            if len(self._open) > self._OPEN_LIMIT:
                self._open.popitem(last=False)
        return self._open[e]

    def slot_windows(self, plan: SlotPlan, rng: np.random.Generator, stats: LoaderStats) -> Iterator[Window]:
        spec = self.spec
        for seg in plan.segments:  # count corruption once: on the slot owning the step
            ep = self.episodes[seg.episode]
            own = owned_steps(seg, spec, ep.length)
            for record in ep.errors:
                if record["index"] in own:
                    stats.recount(record)
        items = [(s.episode, t) for s in plan.segments for t in range(s.t_start, s.t_stop)]
        order = rng.permutation(len(items)) if self.shuffle else range(len(items))
        for j in order:
            e, t = items[j]
            small, L = self._small[e], self.episodes[e].length
            obs_idx, act_idx = spec.obs_steps(t, L), spec.action_steps(t, L)
            if not (
                small[META_OK][obs_idx].all() and small[IMAGES_OK][obs_idx].all() and small[META_OK][act_idx].all()
            ):
                stats.dropped_windows += 1
                continue
            feats = np.asarray(self._features(e)[obs_idx])  # (T_o, N, V, F)
            V = feats.shape[2]
            if self.use_variants and V > 1:
                pick = rng.integers(1, V, size=feats.shape[:2])  # (T_o, N): one jittered copy each
            else:
                pick = np.zeros(feats.shape[:2], np.int64)
            obs = np.take_along_axis(feats, pick[:, :, None, None], axis=2)[:, :, 0]  # (T_o, N, F)
            yield Window(
                episode=e,
                t=t,
                obs=obs,
                camera_valid=small[CAMERA_VALID][obs_idx],
                joints=small[JOINTS][obs_idx],
                action=small[ACTION][act_idx],
            )
