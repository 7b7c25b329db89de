"""``panoptes bench fk``: camera poses from joint angles (``CameraKinematics``, pytorch-kinematics).

- ``batched``: one call for a batch of configurations (what training and inference do: B x T_o at once).
- ``per-config`` (``--baseline``): the naive path, one call per configuration.
Both for the experiment's cameras; figures per configuration and per call.
"""

from __future__ import annotations

import argparse
from statistics import median
from typing import Any

from panoptes.lab.bench.common import Figure, emit, interleaved, log
from panoptes.lab.bench.workloads import bench_config, config_summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--configs", type=int, default=1000, help="joint configurations per batched call")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    import torch

    from panoptes.observations import get_variant
    from panoptes.robot.kinematics import CameraKinematics
    from panoptes.robot.registry import get_robot

    cfg = bench_config(args.experiment, args.overrides, args.weights)
    robot = get_robot(cfg.robot)
    cameras = list(get_variant(cfg.observation.variant).cameras_for(get_robot(cfg.robot)))
    fk = CameraKinematics(robot, cameras)
    lo, hi = (torch.as_tensor(robot.joint_limits[:, i], dtype=torch.float32) for i in (0, 1))
    q = lo + (hi - lo) * torch.rand(args.configs, robot.n_joints, generator=torch.Generator().manual_seed(0))
    policy_batch = q[: cfg.policy.T_o][None]  # (1, T_o, J): one inference call's poses
    n_single = min(args.configs, 100)

    variants = {
        "batched": lambda i: fk(q),
        "inference-call": lambda i: fk(policy_batch),
    }
    if args.baseline:
        variants["per-config"] = lambda i: [fk(q[k : k + 1]) for k in range(n_single)]
    log(f"fk: {len(cameras)} cameras, {args.configs} configurations, {args.repeats} repeats")
    with torch.no_grad():
        times = interleaved(variants, args.repeats, warmup=2)
    config = config_summary(cfg, cameras=len(cameras), configs=args.configs)
    per_config = {
        "batched": [t / args.configs for t in times["batched"]],
        "inference-call": [t / cfg.policy.T_o for t in times["inference-call"]],
    }
    if args.baseline:
        per_config["per-config"] = [t / n_single for t in times["per-config"]]
    records = []
    for name, samples in per_config.items():
        ratio = None
        if args.baseline and name == "batched":
            ratio = {"speedup_vs_per_config": median(per_config["per-config"]) / median(samples)}
        fig = Figure(
            bench="fk",
            figure="seconds_per_config",
            variant=name,
            unit="s",
            samples=samples,
            config=config,
            ratio=ratio,
            extra={"call_s": median(times[name]) / (n_single if name == "per-config" else 1)},
        )
        records.append(emit(fig))
    return records
