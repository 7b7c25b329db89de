"""DemoDataModule: demonstration shards -> training batches (contracts.md), for Lightning.

``setup()`` reads the manifest, checks the robot description id and that the observation variant's
cameras were recorded, computes ``.stats`` on the train split, and finds the image size. With
``data.feature_cache`` it builds or reuses the frozen-feature cache (``prepare_data`` does that once
per node under DDP; ``setup`` then only reuses it) and the loaders yield ``features`` instead of
``images``. Loaders are ``WindowLoader``s over the manifest's train/val episodes: the plan in
``panoptes.data.plan`` splits them exactly once over ranks (the trainer's, or torch.distributed's)
and workers, with the trainer's epoch as the shuffle seed.

Batches: ``images`` uint8 (B, T_o, N_cam, H, W, 3) or ``features`` float32 (B, T_o, N_cam, F),
``camera_valid`` bool (B, T_o, N_cam), ``joints`` float32 (B, T_o, J), ``action`` float32 (B, T_p, J),
plus the window identity ``episode`` / ``t`` int64 (B,) (``episode`` indexes ``episode_ids(split)``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch

from panoptes.config import ExperimentConfig
from panoptes.data.feature_dataset import FeatureWindows
from panoptes.data.features import (
    CacheEncoder,
    CacheSettings,
    FeatureCache,
    FeatureJitter,
    build_feature_cache,
)
from panoptes.data.plan import WindowSpec
from panoptes.data.reader import EpisodeSource, episode_sources, iter_step_chunks
from panoptes.data.statistics import NormalizerStats, check_robot, compute_statistics
from panoptes.data.windows import ImageWindows, PlannedWindows, WindowLoader
from panoptes.data.writer import read_manifest
from panoptes.errors import DataError
from panoptes.observations import get_variant
from panoptes.robot.description import RobotDescription

log = logging.getLogger(__name__)

SPLITS = ("train", "val")


def check_cameras(
    manifest: dict[str, Any], cameras: list[str], variant: str, root: Path, robot: RobotDescription
) -> None:
    """Every camera the variant needs must have been recorded."""
    from panoptes import catalogue

    recorded = list(manifest["cameras"])
    missing = [c for c in cameras if c not in recorded]
    if missing:
        fits = [
            n
            for n in catalogue.observations.names()
            if set(catalogue.observations.get(n).cameras_for(robot)) <= set(recorded)
        ]
        raise DataError(
            f"observation variant {variant!r} needs camera(s) {missing}, which {root / 'manifest.json'} did not record "
            f"(recorded: {recorded}). Record them, or choose a variant whose cameras were recorded: {fits or 'none'}"
        )


class DemoDataModule(pl.LightningDataModule):
    def __init__(
        self,
        cfg: ExperimentConfig,
        robot: RobotDescription,
        encoder: CacheEncoder | None = None,
        *,
        jitter: FeatureJitter | None = None,
    ) -> None:
        """``encoder``: the frozen encoder the feature cache runs (``data.feature_cache``); ``jitter``: the
        colour jitter of its jittered copies (``data.feature_jitter_variants``). ``training/fit.py`` passes
        the policy's; the data module never builds either."""
        super().__init__()
        self.cfg = cfg
        self.robot = robot
        self.encoder = encoder
        self.jitter = jitter
        self.variant = get_variant(cfg.observation.variant)
        self.variant.check(robot)
        self.camera_names: list[str] = list(self.variant.cameras_for(robot))
        self.root = Path(cfg.data.path)
        pad_after = cfg.data.pad_after if cfg.data.pad_after is not None else cfg.policy.T_a - 1
        self.spec = WindowSpec(T_o=cfg.policy.T_o, T_p=cfg.policy.T_p, pad_after=pad_after)
        self.manifest: dict[str, Any] | None = None
        self.stats: NormalizerStats | None = None
        self.image_hw: tuple[int, int] | None = None
        self.feature_cache: FeatureCache | None = None
        self._sources: dict[str, list[EpisodeSource]] = {}
        self._loaders: dict[str, WindowLoader] = {}
        self.resume_train_at: dict[str, int] | None = None  # the loader position of a resumed run

    # ---- Lightning hooks ---------------------------------------------------------------------------

    def prepare_data(self) -> None:
        if self.cfg.data.feature_cache:
            self._read_manifest()
            self.feature_cache = self._build_cache()

    def setup(self, stage: str | None = None) -> None:
        if self.stats is not None:
            return
        manifest = self._read_manifest()
        sources = episode_sources(self.root, manifest)
        self._sources = {s: [e for e in sources if e.split == s] for s in SPLITS}
        self.stats = compute_statistics(self.root, self.robot, self.camera_names)
        self.image_hw = self._probe_image_hw()
        if self.cfg.data.feature_cache and self.feature_cache is None:
            self.feature_cache = self._build_cache()

    def train_dataloader(self) -> WindowLoader:
        return self._loader("train")

    def val_dataloader(self) -> WindowLoader | list:
        if not self._sources.get("val"):
            self._need_setup()
            log.info("%s has no val episodes: validation is skipped", self.root)
            return []
        return self._loader("val")

    # ---- what the system may read ------------------------------------------------------------------

    def episode_ids(self, split: str) -> list[str]:
        """The episode ids a batch's ``episode`` indices refer to."""
        self._need_setup()
        return [s.episode_id for s in self._sources[split]]

    # ---- internals ----------------------------------------------------------------------------------

    def _need_setup(self) -> None:
        if self.stats is None:
            raise RuntimeError("DemoDataModule.setup() has not run; call it (Lightning does) before asking for loaders")

    def _read_manifest(self) -> dict[str, Any]:
        if self.manifest is None:
            manifest = read_manifest(self.root)
            check_robot(manifest, self.robot, self.root)
            check_cameras(manifest, self.camera_names, self.variant.name, self.root, self.robot)
            self.manifest = manifest
        return self.manifest

    def _probe_image_hw(self) -> tuple[int, int]:
        """The dataset's image size, from its first decodable step (every batch must share it)."""
        for src in self._sources["train"] + self._sources["val"]:
            for chunk in iter_step_chunks(
                src, self.camera_names, decode_batch=1, skip_corrupt=True, stop=min(src.length, 4)
            ):
                if chunk.images[0] is not None:
                    return tuple(int(x) for x in chunk.images[0].shape[1:3])
        raise DataError(f"{self.root}: no decodable step in the first steps of any episode; run validate_dataset on it")

    def _build_cache(self) -> FeatureCache:
        d = self.cfg.data
        if d.feature_jitter_variants and self.jitter is None:
            raise ValueError(
                f"data.feature_jitter_variants={d.feature_jitter_variants} needs the colour jitter of the jittered "
                "copies: pass jitter= to DemoDataModule (training passes panoptes.policy.augment.CacheJitter), or set "
                "data.feature_jitter_variants=0"
            )
        jitter = self.jitter if d.feature_jitter_variants else None
        settings = CacheSettings(
            cameras=tuple(self.camera_names),
            center_crop=self.cfg.observation.center_crop,
            precision=d.feature_precision,
            jitter_variants=d.feature_jitter_variants,
            jitter_id=jitter.identity if jitter is not None else None,
            decode_batch=d.decode_batch,
            skip_corrupt=d.skip_corrupt,
        )
        return build_feature_cache(self.root, self._encoder(), settings, cache_dir=d.cache_dir, jitter=jitter)

    def _encoder(self) -> CacheEncoder:
        if self.encoder is None:
            raise ValueError(
                "data.feature_cache=true needs the frozen encoder to run over the frames: pass encoder= to "
                "DemoDataModule (training passes the policy's), or set data.feature_cache=false"
            )
        return self.encoder

    def _rank_world(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is not None:
            return trainer.global_rank, trainer.world_size
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _loader(self, split: str) -> WindowLoader:
        self._need_setup()
        if not self._sources[split]:
            raise DataError(f"{self.root} has no {split} episodes (splits: {self.manifest['splits']})")
        d, train = self.cfg.data, split == "train"
        rank, world_size = self._rank_world()
        common = dict(
            spec=self.spec,
            batch_size=d.batch_size,
            shuffle=train,
            seed=self.cfg.train.seed,
            rank=rank,
            world_size=world_size,
        )
        dataset: PlannedWindows
        if self.feature_cache is not None:
            by_id = {e.episode_id: e for e in self.feature_cache.episodes}
            dataset = FeatureWindows(
                episodes=[by_id[s.episode_id] for s in self._sources[split]],
                use_variants=train and self.cfg.jitter.enabled,
                **common,
            )
        else:
            dataset = ImageWindows(
                sources=self._sources[split],
                cameras=self.camera_names,
                shuffle_buffer=d.shuffle_buffer if train else 0,
                decode_batch=d.decode_batch,
                skip_corrupt=d.skip_corrupt,
                image_hw=self.image_hw,
                **common,
            )
        trainer = self.trainer
        epoch_fn = (lambda: trainer.current_epoch) if trainer is not None else None
        # the batches of this epoch already trained on, read when a checkpoint is saved (resume mid-epoch)
        done_fn = (lambda: trainer.fit_loop.epoch_loop.batch_progress.current.processed) if train and trainer else None
        loader = WindowLoader(
            dataset, num_workers=d.num_workers, pin_memory=torch.cuda.is_available(), epoch_fn=epoch_fn, name=split,
            batches_done_fn=done_fn,
        )  # fmt: skip
        if train and self.resume_train_at:  # set by the resume callback before Lightning builds the loader
            loader.load_state_dict(self.resume_train_at)
            self.resume_train_at = None
        self._loaders[split] = loader
        return loader
