"""``panoptes bench data``: the shard loader against a raw decode loop over the same shards.

- ``raw`` (``--baseline``): the least a loader must do: read each shard's tar stream once and decode
  every JPEG of the variant's cameras (OpenCV, BGR -> RGB), stacking each step's frames. No windows,
  no batches, no shuffling. Samples are steps.
- ``reader`` (with ``--baseline``): the shard reader alone (``iter_step_chunks``: the same, plus
  parsing each step's meta and checking it), to show where a loader's time goes.
- ``loader-wK``: ``DemoDataModule``'s training loader (windows of T_o observations and T_p actions,
  shuffled, batched, split by rank and worker) with K DataLoader workers, one epoch. Samples are
  training windows (each frame is still decoded once an epoch: windows share their frames).

Peak memory (``--memory``): one loader epoch over the dataset and over one twice its size, each in its
own process, against the dataset's size on disk: a loader holding the dataset in RAM (as the
release's replay buffer does) grows with it, a streaming one does not.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

from panoptes.keys import ACTION
from panoptes.lab.bench.common import Figure, emit, interleaved, log, measured, target
from panoptes.lab.bench.workloads import bench_config, config_summary

TARGET_FRACTION = 0.8  # the loader reaches >= 80 % of the raw decode loop's rate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, help="an existing dataset (default: a generated one)")
    p.add_argument("--episodes", type=int, default=10, help="synthetic episodes to write and read")
    p.add_argument("--steps", type=int, default=40, help="steps per generated episode")
    p.add_argument("--image-size", type=int, default=224, help="generated frames' side")
    p.add_argument("--batch-size", type=int, default=8, help="windows per batch")
    p.add_argument("--workers", default="0,2", help="DataLoader worker counts to measure, comma-separated")
    p.add_argument("--memory", action="store_true", help="peak RSS for this dataset and one twice its size")
    p.add_argument("--no-isolate", dest="isolate", action="store_false", help="memory probes in this process (tests)")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    cfg = bench_config(args.experiment, args.overrides, args.weights)
    workers = [int(w) for w in args.workers.split(",") if w.strip()]
    records = []
    with tempfile.TemporaryDirectory(prefix="panoptes-bench-data-") as tmp:
        root = (
            Path(args.data) if args.data else _dataset(cfg, Path(tmp) / "a", args.episodes, args.steps, args.image_size)
        )
        records += throughput(cfg, args, root, workers)
        if args.memory:
            big = (
                _dataset(cfg, Path(tmp) / "b", 2 * args.episodes, args.steps, args.image_size)
                if not args.data
                else None
            )
            records += memory(cfg, args, [root] + ([big] if big else []), workers)
    return records


def _dataset(cfg, root: Path, episodes: int, steps: int, side: int) -> Path:
    from panoptes.data.synthetic import write_synthetic_dataset
    from panoptes.observations import get_variant
    from panoptes.robot.registry import get_robot

    cameras = list(get_variant(cfg.observation.variant).cameras_for(get_robot(cfg.robot)))
    log(f"data: writing {episodes} episodes x {steps} steps x {len(cameras)} cameras at {side}x{side}")
    write_synthetic_dataset(root, get_robot(cfg.robot), episodes, steps, side, cameras=cameras, val_every=10_000)
    return root


def raw_decode(root: Path, cameras: list[str]) -> int:
    """Decode every step's frames of every shard, in order; -> steps decoded."""
    import cv2
    import numpy as np
    from webdataset.tariterators import base_plus_ext, tar_file_iterator

    from panoptes.data.reader import episode_sources
    from panoptes.data.schema import image_field

    wanted = {image_field(c): i for i, c in enumerate(cameras)}
    steps = 0
    for src in episode_sources(root):
        with open(src.path, "rb") as f:
            key, frames = None, {}
            for member in tar_file_iterator(f):
                k, suffix = base_plus_ext(member["fname"])
                if k != key and frames:
                    np.stack([frames[i] for i in range(len(cameras))])
                    steps += 1
                    frames = {}
                key = k
                if suffix in wanted:
                    bgr = cv2.imdecode(np.frombuffer(member["data"], np.uint8), cv2.IMREAD_COLOR)
                    frames[wanted[suffix]] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if frames:
                np.stack([frames[i] for i in range(len(cameras))])
                steps += 1
    return steps


def reader_decode(root: Path, cameras: list[str], decode_batch: int) -> int:
    """The shard reader alone (``iter_step_chunks``: tar, meta, JPEGs), every step decoded; -> steps."""
    from panoptes.data.reader import episode_sources, iter_step_chunks

    steps = 0
    for src in episode_sources(root):
        for chunk in iter_step_chunks(src, cameras, decode_batch=decode_batch):
            steps += len(chunk)
    return steps


def _loader(cfg, root: Path, batch: int, num_workers: int):
    from panoptes.data.datamodule import DemoDataModule
    from panoptes.robot.registry import get_robot

    cfg.data.path = str(root)
    cfg.data.batch_size = batch
    cfg.data.num_workers = num_workers
    cfg.data.feature_cache = False
    dm = DemoDataModule(cfg, get_robot(cfg.robot))
    dm.setup("fit")
    return dm.train_dataloader(), dm


def loader_epoch(loader) -> int:
    return sum(int(batch[ACTION].shape[0]) for batch in loader)


def throughput(cfg, args, root: Path, workers: list[int]) -> list[dict[str, Any]]:
    from panoptes.observations import get_variant
    from panoptes.robot.registry import get_robot

    cameras = list(get_variant(cfg.observation.variant).cameras_for(get_robot(cfg.robot)))
    loaders = {f"loader-w{w}": _loader(cfg, root, args.batch_size, w)[0] for w in workers}
    counts: dict[str, int] = {}

    def timed(name, fn):
        def call(i):
            counts[name] = fn()

        return call

    variants = {}
    if args.baseline:
        variants["raw"] = timed("raw", lambda: raw_decode(root, cameras))
        variants["reader"] = timed("reader", lambda: reader_decode(root, cameras, cfg.data.decode_batch))
    for name, loader in loaders.items():
        variants[name] = timed(name, lambda loader=loader: loader_epoch(loader))
    log(f"data: {list(variants)} over {root}, {args.repeats} repeats, interleaved")
    times = interleaved(variants, args.repeats, warmup=1)
    size_mb = sum(f.stat().st_size for f in root.glob("*.tar")) / 2**20
    config = config_summary(
        cfg,
        dataset=str(root),
        dataset_mb=round(size_mb, 1),
        cameras=len(cameras),
        batch=args.batch_size,
        steps=counts.get("raw"),
    )
    records = []
    raw_rate = counts["raw"] / median(times["raw"]) if "raw" in times else None
    raw_epoch = median(times["raw"]) if "raw" in times else None
    for name, t in times.items():
        rates = [counts[name] / s for s in t]
        ratio, tgt = None, None
        if raw_epoch and name != "raw":
            # Both per pass over the same shards (the loader's epoch decodes only the steps its windows
            # observe), and per sample (windows for the loader, steps for the raw loop).
            ratio = {"pass_rate_vs_raw": raw_epoch / median(t), "sample_rate_vs_raw": median(rates) / raw_rate}
            if name.startswith("loader"):
                what = "loader: passes over the shards per second / the raw decode loop's"
                tgt = target(TARGET_FRACTION, raw_epoch / median(t), at_most=False, what=what)
        extra = {"samples": counts[name], "pass_s": median(t)}
        if name in ("raw", "reader"):
            extra["jpeg_per_s"] = median(rates) * len(cameras)
        fig = Figure(
            bench="data",
            figure="samples_per_s",
            variant=name,
            unit="samples/s",
            samples=rates,
            config=config,
            ratio=ratio,
            target=tgt,
            extra=extra,
        )
        records.append(emit(fig))
    return records


def _memory_probe(
    experiment: str, overrides: list[str], weights: str, root: str, batch: int, num_workers: int
) -> dict[str, Any]:
    cfg = bench_config(experiment, overrides, weights)
    loader, dm = _loader(cfg, Path(root), batch, num_workers)
    start = time.perf_counter()
    n = loader_epoch(loader)
    h, w = dm.image_hw
    steps = sum(e["length"] for e in dm.manifest["episodes"])
    decoded_mb = steps * len(dm.camera_names) * h * w * 3 / 2**20
    return {"samples": n, "seconds": time.perf_counter() - start, "decoded_mb": decoded_mb}


def memory(cfg, args, roots: list[Path], workers: list[int]) -> list[dict[str, Any]]:
    records = []
    for w in workers:
        for root in roots:
            size_mb = sum(f.stat().st_size for f in root.glob("*.tar")) / 2**20
            log(f"data memory: loader-w{w} over {root.name} ({size_mb:.0f} MB) in its own process")
            out = measured(
                _memory_probe,
                isolate=args.isolate,
                experiment=args.experiment,
                overrides=list(args.overrides),
                weights=args.weights,
                root=str(root),
                batch=args.batch_size,
                num_workers=w,
            )
            config = config_summary(cfg, dataset=str(root), dataset_mb=round(size_mb, 1), batch=args.batch_size)
            extra = {
                "dataset_mb": size_mb,
                "decoded_dataset_mb": out["decoded_mb"],
                "main_process_peak_rss_mb": out["peak_rss_mb"],
                "shuffle_buffer_windows": cfg.data.shuffle_buffer,
                "samples": out["samples"],
            }
            fig = Figure(
                bench="data",
                figure="peak_memory_mb",
                variant=f"loader-w{w}",
                unit="MB (PSS, with workers)",
                samples=[out["peak_total_pss_mb"]],
                config=config,
                extra=extra,
            )
            records.append(emit(fig))
    return records
