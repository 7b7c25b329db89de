"""``panoptes bench train``: training throughput and peak memory, with and without the feature cache.

Real training steps through the real path (DemoDataModule -> PolicySystem -> Lightning Trainer with
the EMA callback) on a generated dataset, each variant in its own process (so its peak RSS is its
own):

- ``cache``: the frozen-feature cache (``data.feature_cache=true``): the encoder ran once per frame
  before training, each step trains on features.
- ``baseline`` (``--baseline``): no feature cache: every step decodes the frames and runs the frozen
  encoder on T_o x N_cam images per sample (what the authors' code does).
- ``cache-ema-whole`` (``--ema-compare``): as ``cache``, with Lightning's whole-model EMA (the frozen
  encoder averaged too), the before of ``training/ema.py``'s fix.
- ``cache-jitterK`` (``--jitter-variants K``): the cache holding K colour-jittered copies per frame
  (``data.feature_jitter_variants``), training on a random one each time.

Step time is the wall time between the ends of consecutive steps (data, forward, backward,
optimiser, EMA), the first step excluded; samples/s is the batch size over it.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

from panoptes import threads
from panoptes.lab.bench.common import Figure, emit, log, measured, target
from panoptes.lab.bench.workloads import REFERENCE, bench_config, config_summary, is_paper_config

TARGET_VS_REFERENCE = 30.0  # >= 30x the reference's samples/s with the cache, paper configuration
EPISODE_STEPS = 40  # longest generated episode; shorter when fewer windows are needed


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch-size", type=int, default=None, help="default: the experiment's data.batch_size")
    p.add_argument("--num-workers", type=int, default=None, help="default: the experiment's data.num_workers")
    p.add_argument("--ema-compare", action="store_true", help="also the whole-model EMA (before the fix)")
    p.add_argument("--jitter-variants", type=int, default=0, help="also a cache with K jittered copies per frame")
    p.add_argument("--data", default=None, help="an existing dataset (default: a generated one of the right size)")
    p.add_argument("--image-size", type=int, default=None, help="generated frames' side (default: the encoder's input)")
    p.add_argument("--no-isolate", dest="isolate", action="store_false", help="run variants in this process (tests)")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    cfg = bench_config(args.experiment, args.overrides, args.weights)
    batch = args.batch_size or cfg.data.batch_size
    steps = args.repeats + 2  # the first step's end starts the clock, one more is dropped as warm-up
    with tempfile.TemporaryDirectory(prefix="panoptes-bench-train-") as tmp:
        data = Path(args.data) if args.data else _dataset(cfg, Path(tmp) / "data", batch * steps, args.image_size)
        common = {
            "experiment": args.experiment,
            "overrides": list(args.overrides),
            "weights": args.weights,
            "data": str(data),
            "cache_dir": str(Path(tmp) / "features"),  # not a key: a folder name
            "batch": batch,
            "steps": steps,
            "num_workers": args.num_workers,
        }
        variants = {"cache": {"feature_cache": True, "trainable_only": True, "jitter_variants": 0}}
        if args.ema_compare:
            variants["cache-ema-whole"] = {"feature_cache": True, "trainable_only": False, "jitter_variants": 0}
        if args.jitter_variants:
            variants[f"cache-jitter{args.jitter_variants}"] = {
                "feature_cache": True,
                "trainable_only": True,
                "jitter_variants": args.jitter_variants,
            }
        if args.baseline:
            variants["baseline"] = {"feature_cache": False, "trainable_only": True, "jitter_variants": 0}
        builds = {}
        for k in sorted({v["jitter_variants"] for v in variants.values() if v["feature_cache"]}):
            log(f"train: building the feature cache ({k} jittered copies per frame) in its own process")
            builds[k] = measured(build_cache, isolate=args.isolate, **common, jitter_variants=k)
        results = {}
        for name, v in variants.items():
            log(f"train: {cfg.name} variant {name}, batch {batch}, {steps} steps, in its own process")
            results[name] = measured(train_steps, isolate=args.isolate, **common, **v)
    return _figures(cfg, args, batch, results, variants) + _cache_figures(cfg, builds)


def _dataset(cfg, root: Path, windows: int, image_size: int | None) -> Path:
    from panoptes.data.plan import WindowSpec
    from panoptes.data.synthetic import write_synthetic_dataset
    from panoptes.encoders.base import build_encoder
    from panoptes.observations import get_variant
    from panoptes.robot.registry import get_robot

    robot = get_robot(cfg.robot)
    side = image_size or build_encoder(cfg.encoder).spec.input_size
    spec = WindowSpec(T_o=cfg.policy.T_o, T_p=cfg.policy.T_p, pad_after=cfg.policy.T_a - 1)
    length = next(n for n in range(1, EPISODE_STEPS + 1) if spec.n_windows(n) >= windows or n == EPISODE_STEPS)
    episodes = max(1, math.ceil(windows / spec.n_windows(length)))
    cameras = list(get_variant(cfg.observation.variant).cameras_for(get_robot(cfg.robot)))
    log(f"train: writing {episodes} episodes x {length} steps x {len(cameras)} cameras at {side}x{side}")
    write_synthetic_dataset(root, robot, episodes, length, side, cameras=cameras, val_every=10_000)
    return root


def _cfg(experiment, overrides, weights, data, cache_dir, batch, num_workers, feature_cache, jitter_variants):
    more = [
        f"data.path={data}",
        f"data.cache_dir={cache_dir}",
        f"data.batch_size={batch}",
        f"data.feature_cache={str(feature_cache).lower()}",
        f"data.feature_jitter_variants={jitter_variants}",
    ]
    if num_workers is not None:
        more.append(f"data.num_workers={num_workers}")
    return bench_config(experiment, [*overrides, *more], weights)


def _system_and_data(cfg):
    import torch

    from panoptes.robot.registry import get_robot
    from panoptes.training.fit import system_and_data

    robot = get_robot(cfg.robot)
    torch.manual_seed(0)  # the same random encoder in every process: the cache key matches
    return system_and_data(cfg, robot)


def build_cache(*, jitter_variants: int, **common: Any) -> dict[str, Any]:
    """In a fresh process: encode every frame of the dataset once (the cache a training run reuses)."""
    common.pop("steps")
    cfg = _cfg(**common, feature_cache=True, jitter_variants=jitter_variants)
    system, datamodule = _system_and_data(cfg)
    start = time.perf_counter()
    datamodule.setup("fit")
    seconds = time.perf_counter() - start
    cache = datamodule.feature_cache
    return {
        "build_s": seconds,
        "frames": sum(e.length for e in cache.episodes) * len(datamodule.camera_names),
        "variants_per_frame": cache.episodes[0].n_variants,
        "bytes": sum(f.stat().st_size for e in cache.episodes for f in e.path.iterdir()),
        "precision": cfg.data.feature_precision,
    }


def train_steps(
    *,
    steps: int,
    trainable_only: bool,
    feature_cache: bool,
    jitter_variants: int,
    **common: Any,
) -> dict[str, Any]:
    """In a fresh process: ``steps`` training steps (on the cache ``build_cache`` made, if any)."""
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import Callback

    from panoptes.training.callbacks import FollowTheLoad
    from panoptes.training.ema import PowerEMA

    cfg = _cfg(**common, feature_cache=feature_cache, jitter_variants=jitter_variants)
    system, datamodule = _system_and_data(cfg)
    datamodule.setup("fit")
    system.set_stats(datamodule.stats)
    if feature_cache and datamodule.feature_cache.built:
        raise RuntimeError("the feature cache was not built before the timed run; this is a bug in the bench")

    ends: list[float] = []
    ema_s: list[float] = []

    class TimedEMA(PowerEMA):
        def on_train_batch_end(self, *a, **k):
            t = time.perf_counter()
            super().on_train_batch_end(*a, **k)
            ema_s.append(time.perf_counter() - t)

    class StepClock(Callback):
        def on_train_batch_end(self, *a, **k):
            ends.append(time.perf_counter())

    ema = TimedEMA(power=cfg.ema.power, max_decay=cfg.ema.max_decay, trainable_only=trainable_only)
    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=steps,
        max_epochs=1000,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        precision=cfg.train.precision,
        callbacks=[ema, FollowTheLoad(), StepClock()],  # the clock last: after the EMA update
    )
    trainer.fit(system, datamodule=datamodule)
    step_s = [b - a for a, b in zip(ends, ends[1:])][1:]  # drop the first interval (warm-up)
    average = ema._average_model
    if trainable_only:
        averaged = sum(t.numel() for t in average.average.values())
    else:
        averaged = sum(t.numel() for t in average.module.state_dict().values())
    trainable, frozen = system.policy.parameter_counts()
    return {
        "step_s": step_s,
        "ema_s": ema_s[2:],  # the first updates copy instead of averaging
        "ema_elements": averaged,
        "params_trainable": trainable,
        "params_frozen": frozen,
        "images_per_step": 0 if feature_cache else common["batch"] * cfg.policy.T_o * len(datamodule.camera_names),
        "thread_changes": threads.governor_changes(),  # (before, after, other processes' cores) while it ran
    }


def _figures(cfg, args, batch: int, results: dict[str, dict], variants: dict[str, dict]) -> list[dict[str, Any]]:
    paper = is_paper_config(cfg)
    records = []
    base = results.get("baseline")
    base_rate = batch / median(base["step_s"]) if base else None
    for name, r in results.items():
        v = variants[name]
        rate = [batch / s for s in r["step_s"]]
        config = config_summary(
            cfg,
            batch=batch,
            feature_cache=v["feature_cache"],
            ema=("trainable parameters" if v["trainable_only"] else "whole model (Lightning's default)"),
            jitter_variants=v["jitter_variants"],
            train_precision=cfg.train.precision,
            num_workers=args.num_workers if args.num_workers is not None else cfg.data.num_workers,
        )
        ratio, tgt = {}, None
        if base_rate and name != "baseline":
            ratio["vs_baseline"] = median(rate) / base_rate
        stored = None
        if paper and batch == 2:  # a stored figure from another day: context, not the headline
            stored = {
                "value": REFERENCE.train_samples_per_s,
                "ratio": round(median(rate) / REFERENCE.train_samples_per_s, 3),
                "note": "stored reference, not measured in this run",
            }
            if name == "cache":
                tgt = target(
                    TARGET_VS_REFERENCE * REFERENCE.train_samples_per_s,
                    median(rate),
                    at_most=False,
                    what="paper configuration with the feature cache: >= 30x the stored reference's 0.087 samples/s",
                )
        extra = {
            "step_s": median(r["step_s"]),
            "peak_rss_mb": r["peak_rss_mb"],
            "images_encoded_per_step": r["images_per_step"],
            "thread_changes": r.get("thread_changes", []),
        }
        if stored:
            extra["stored_reference"] = stored
        if paper and batch == 2:
            extra["reference_peak_rss_mb"] = REFERENCE.train_peak_gb * 1024
        records.append(
            emit(
                Figure(
                    bench="train",
                    figure="samples_per_s",
                    variant=name,
                    unit="samples/s",
                    samples=rate,
                    config=config,
                    ratio=ratio,
                    target=tgt,
                    extra=extra,
                )
            )
        )
        mem_extra = {"with_workers_pss_mb": r["peak_total_pss_mb"], "isolated": r["isolated"]}
        if paper and batch == 2:
            mem_extra["reference_mb"] = REFERENCE.train_peak_gb * 1024
        fig = Figure(
            bench="train",
            figure="peak_rss_mb",
            variant=name,
            unit="MB",
            samples=[r["peak_rss_mb"]],
            config=config,
            extra=mem_extra,
        )
        records.append(emit(fig))
        if r["ema_s"]:
            ema_extra = {
                "elements_averaged": r["ema_elements"],
                "params_trainable": r["params_trainable"],
                "params_frozen": r["params_frozen"],
            }
            fig = Figure(
                bench="train",
                figure="ema_update_s",
                variant=name,
                unit="s",
                samples=r["ema_s"],
                config=config,
                extra=ema_extra,
            )
            records.append(emit(fig))
    if "cache-ema-whole" in results and results["cache"]["ema_s"] and results["cache-ema-whole"]["ema_s"]:
        before, after = results["cache-ema-whole"], results["cache"]
        fig = Figure(
            bench="train",
            figure="ema_fix_step_s",
            variant="cache",
            unit="s",
            samples=after["step_s"],
            config=config_summary(cfg, batch=batch, feature_cache=True),
            ratio={
                "step_speedup": median(before["step_s"]) / median(after["step_s"]),
                "ema_update_speedup": median(before["ema_s"]) / median(after["ema_s"]),
            },
            extra={
                "before_step_s": median(before["step_s"]),
                "before_ema_update_s": median(before["ema_s"]),
                "after_ema_update_s": median(after["ema_s"]),
                "before_peak_rss_mb": before["peak_rss_mb"],
                "after_peak_rss_mb": after["peak_rss_mb"],
            },
        )
        records.append(emit(fig))
    return records


def _cache_figures(cfg, builds: dict[int, dict]) -> list[dict[str, Any]]:
    """Building the cache, per number of jittered copies: the other side of the K trade-off."""
    records = []
    clean = builds.get(0)
    for k, c in builds.items():
        ratio = (
            {"build_time_vs_clean": c["build_s"] / clean["build_s"], "size_vs_clean": c["bytes"] / clean["bytes"]}
            if clean and k
            else None
        )
        fig = Figure(
            bench="train",
            figure="cache_build_images_per_s",
            variant=f"jitter{k}" if k else "clean",
            unit="images/s",
            samples=[c["frames"] * c["variants_per_frame"] / c["build_s"]],
            config=config_summary(cfg, jitter_variants=k, feature_precision=c["precision"]),
            ratio=ratio,
            extra={
                "build_s": c["build_s"],
                "frames": c["frames"],
                "variants_per_frame": c["variants_per_frame"],
                "cache_mb": c["bytes"] / 2**20,
                "peak_rss_mb": c["peak_rss_mb"],
            },
        )
        records.append(emit(fig))
    return records
