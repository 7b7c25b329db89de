"""``panoptes bench precision``: how far bf16 moves the engine's actions from fp32.

The inference engine at each precision against the fp32 engine, the same observations and the same
generator seed per call: the largest and the median over calls of the largest joint difference (rad).
The policy is a trained checkpoint (``--checkpoint``) on the frames of a recorded episode
(``--data``: the last episode of that dataset), or the experiment's model at random init on random
frames. Random weights say little about a trained model's sensitivity; a checkpoint is what counts.
"""

from __future__ import annotations

import argparse
from statistics import median
from typing import Any

import numpy as np

from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS
from panoptes.lab.bench.common import Figure, emit, log
from panoptes.lab.bench.workloads import ObservationStream, bench_config, build_policy, config_summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: the experiment at random init)")
    p.add_argument("--data", default=None, help="dataset whose last episode gives the frames (with --checkpoint)")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    import torch

    from panoptes.policy.inference import InferenceConfig, InferenceEngine

    if args.checkpoint:
        from panoptes.training.checkpoint import load_policy

        loaded = load_policy(args.checkpoint)
        policy, cfg = loaded.policy, loaded.cfg
        if not args.data:
            raise SystemExit("bench precision --checkpoint needs --data DIR: the recorded frames to run it on")
        observations = _recorded(policy, args.data, args.repeats)
    else:
        cfg = bench_config(args.experiment, args.overrides, args.weights)
        policy, robot = build_policy(cfg)
        S = policy.encoder.spec.input_size
        stream = ObservationStream(robot, policy.n_cameras, policy.T_o, (S, S), 2 * args.repeats + 2)
        observations = [stream.obs(2 * k + 1) for k in range(args.repeats)]  # both steps new each call
    reference = InferenceEngine(policy, InferenceConfig(precision="fp32"))
    engines = {
        "auto": InferenceConfig(),
        "bf16": InferenceConfig(precision="bf16"),
        "bf16-unprepared": InferenceConfig(precision="bf16", prepare_encoder=False),
    }
    log(f"precision: {cfg.name}, {len(observations)} calls, engines {list(engines)} against fp32")
    records = []
    for name, ecfg in engines.items():
        engine = InferenceEngine(policy, ecfg)
        diffs = []
        for i, obs in enumerate(observations):
            ref = reference.predict_action(obs, generator=torch.Generator().manual_seed(i))
            got = engine.predict_action(obs, generator=torch.Generator().manual_seed(i))
            diffs.append((got - ref).abs().max().item())
        fig = Figure(
            bench="precision",
            figure="action_diff_vs_fp32_rad",
            variant=name,
            unit="rad",
            samples=diffs,
            config={
                **config_summary(cfg),
                "engine": engine.describe(),
                "checkpoint": args.checkpoint,
                "frames": args.data or "random",
            },
            extra={"max_rad": max(diffs), "median_rad": median(diffs)},
        )
        records.append(emit(fig))
    return records


def _recorded(policy, root: str, n: int) -> list[dict[str, np.ndarray]]:
    """``n`` observation windows (T_o consecutive steps) spread over the last episode of ``root``."""
    from panoptes.data.reader import episode_sources, iter_step_chunks
    from panoptes.data.writer import read_manifest

    src = list(episode_sources(root, read_manifest(root)))[-1]
    steps = []
    for chunk in iter_step_chunks(src, policy.camera_names):
        steps += [(chunk.images[i], chunk.joints[i], chunk.camera_valid[i]) for i in range(len(chunk))]
    T = policy.T_o
    ends = np.linspace(T - 1, len(steps) - 1, num=min(n, len(steps) - T + 1)).astype(int)
    out = []
    for k in ends:
        window = steps[k - T + 1 : k + 1]
        if any(s[0] is None for s in window):
            continue
        out.append(
            {
                IMAGES: np.stack([s[0] for s in window])[None],
                JOINTS: np.stack([s[1] for s in window])[None],
                CAMERA_VALID: np.stack([s[2] for s in window])[None],
            }
        )
    if not out:
        raise SystemExit(f"no decodable observation windows in {src.path}")
    return out
