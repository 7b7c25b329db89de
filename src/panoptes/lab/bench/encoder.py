"""``panoptes bench encoder``: the frozen encoder's images per second, as the feature cache and the
runner call it (one batch of ``--batch`` frames at the encoder's input size).

- ``encoder``: ``VisionEncoder.__call__``, which runs the inference copy where the encoder has one
  (EfficientNet-Lite0: batch norms folded into the convolutions, channels-last);
- ``eager`` (``--baseline``): the network's own modules, the path before the copy existed.
Also the largest difference between the two, relative to the features' scale.
"""

from __future__ import annotations

import argparse
from statistics import median
from typing import Any

from panoptes.lab.bench.common import Figure, emit, interleaved, log
from panoptes.lab.bench.workloads import bench_config, config_summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=168, help="frames per call (the cache's: 8 steps x 21 cameras)")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    import torch

    from panoptes.encoders.base import build_encoder

    cfg = bench_config(args.experiment, args.overrides, args.weights)
    encoder = build_encoder(cfg.encoder, center_crop=cfg.observation.center_crop)
    size = encoder.spec.input_size
    pixels = encoder.normalize(torch.rand(args.batch, 3, size, size, generator=torch.Generator().manual_seed(0)))
    variants = {"encoder": lambda i: encoder(pixels)}
    if args.baseline:
        variants["eager"] = lambda i: encoder.backbone(pixels)
    log(f"encoder {encoder.name}: {args.batch} frames of {size} px per call, {args.repeats} repeats")
    with torch.no_grad():
        times = interleaved(variants, args.repeats, warmup=2)
        difference = None
        if args.baseline:
            want = encoder.backbone(pixels)
            difference = float((encoder(pixels) - want).abs().max() / want.abs().max())
    config = config_summary(cfg, frames=args.batch, frozen=encoder.frozen, inference_copy=encoder.fold_for_inference)
    records = []
    for name, samples in times.items():
        ratio = None
        if args.baseline and name == "encoder":
            ratio = {"speedup_vs_eager": median(times["eager"]) / median(samples)}
        fig = Figure(
            bench="encoder",
            figure="images_per_s",
            variant=name,
            unit="images/s",
            samples=[args.batch / t for t in samples],
            config=config,
            ratio=ratio,
            extra={"relative_difference": difference} if name == "encoder" and difference is not None else None,
        )
        records.append(emit(fig))
    return records
