"""``panoptes bench sim``: the simulator's control step, collection and closed-loop evaluation.

- ``control_step_s``: one control period of physics (``SimRobot.step_control``) plus rendering the
  variant's cameras (21 at 96x96 for the whole body) in one pass (``MultiCameraRenderer``); physics
  and rendering alone beside it. ``--baseline`` adds the naive renderer: MuJoCo's ``Renderer``, one
  camera at a time (one scene update and one read-back per camera).
- ``collect_episodes_per_min``: scripted-expert demonstrations written as shards (``sim.collect``).
- ``eval_episodes_per_min`` and ``control_loop_hz``: closed-loop rollouts through the runtime a robot
  uses (fault injector, observation assembler, ``ChunkRunner``) driven by the inference engine, with
  inference beside execution (``asynchronous=True``); ``--baseline`` adds the naive policy path run
  synchronously. The policy is the experiment's at random init: throughput, not scores.

Episodes are shortened with ``--episode-seconds`` (simulated seconds); the real-time factor (simulated
seconds per wall second) does not depend on it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

from panoptes.lab.bench.common import Figure, emit, interleaved, log, target
from panoptes.lab.bench.workloads import bench_config, build_policy, config_summary

TARGET_STEP_S = 0.070  # one control step rendering 21 cameras at 96x96 (rendering alone ~58 ms)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="sweep-easy", help="simulator task (see `panoptes list`)")
    p.add_argument("--size", type=int, default=96, help="render side (square)")
    p.add_argument("--episodes", type=int, default=2, help="collection and evaluation episodes")
    p.add_argument("--episode-seconds", type=float, default=8.0, help="simulated seconds per episode")
    p.add_argument("--skip", default="", help="comma-separated parts to skip: step, collect, eval")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    cfg = bench_config(args.experiment, args.overrides, args.weights)
    records = []
    if "step" not in skip:
        records += control_step(cfg, args)
    if "collect" not in skip:
        records += collection(cfg, args)
    if "eval" not in skip:
        records += closed_loop(cfg, args)
    return records


def _env(task_name: str, size: int, cameras, episode_seconds: float | None = None):
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task

    overrides = {} if episode_seconds is None else {"episode_seconds": episode_seconds}
    return SimRobot(get_task(task_name, **overrides), SimConfig(width=size, height=size, cameras=tuple(cameras)))


def control_step(cfg, args) -> list[dict[str, Any]]:
    import numpy as np

    from panoptes.observations import get_variant
    from panoptes.robot.registry import get_robot
    from panoptes.sim.backend import import_mujoco

    cameras = list(get_variant(cfg.observation.variant).cameras_for(get_robot(cfg.robot)))
    env = _env(args.task, args.size, cameras)
    env.reset(0)
    rng = np.random.default_rng(0)
    limits = env.robot.joint_limits
    mj = import_mujoco()
    naive = None

    def move() -> None:  # a new target each step, so the scene changes between renders
        env.command_joints(rng.uniform(limits[:, 0], limits[:, 1]) * 0.3)

    def step_and_render(i: int) -> None:
        move()
        env.step_control()
        env.render()

    def physics(i: int) -> None:
        move()
        env.step_control()

    def render(i: int) -> None:
        env.render()

    def naive_render(i: int) -> None:
        nonlocal naive
        if naive is None:
            naive = mj.Renderer(env.model, args.size, args.size)
        for name in cameras:
            naive.update_scene(env.data, camera=name)
            naive.render()

    variants = {"step+render": step_and_render, "physics": physics, "render": render}
    if args.baseline:
        variants["render-per-camera"] = naive_render
    log(f"sim: control step with {len(cameras)} cameras at {args.size}x{args.size}, {args.repeats} repeats")
    try:
        times = interleaved(variants, args.repeats, warmup=2)
    finally:
        if naive is not None:
            naive.close()
        env.close()
    config = config_summary(cfg, task=args.task, cameras=len(cameras), size=args.size, substeps=env.config.substeps)
    records = []
    for name, t in times.items():
        ratio, tgt = None, None
        if name == "step+render":
            tgt = target(TARGET_STEP_S, median(t), what="one control step rendering 21 cameras at 96x96")
        if name == "render" and args.baseline:
            ratio = {"speedup_vs_per_camera": median(times["render-per-camera"]) / median(t)}
        fig = Figure(
            bench="sim",
            figure="control_step_s",
            variant=name,
            unit="s",
            samples=t,
            config=config,
            ratio=ratio,
            target=tgt,
        )
        records.append(emit(fig))
    return records


def collection(cfg, args) -> list[dict[str, Any]]:
    from panoptes.sim.collect import CollectConfig, collect

    with tempfile.TemporaryDirectory(prefix="panoptes-bench-sim-") as tmp:
        log(f"sim: collecting {args.episodes} expert episodes of {args.episode_seconds} s ({args.task})")
        c = CollectConfig(
            task=args.task,
            episodes=args.episodes,
            out=str(Path(tmp) / "data"),
            width=args.size,
            height=args.size,
            task_overrides={"episode_seconds": args.episode_seconds},
            progress=False,
        )
        start = time.perf_counter()
        summary = collect(c)
        wall = time.perf_counter() - start
    sim_s = summary.steps / 10.0  # recorded at the observation rate, 10 Hz
    config = config_summary(
        cfg, task=args.task, size=args.size, episode_seconds=args.episode_seconds, episodes=args.episodes
    )
    fig = Figure(
        bench="sim",
        figure="collect_episodes_per_min",
        variant="expert",
        unit="episodes/min",
        samples=[60.0 * args.episodes / wall],
        config=config,
        extra={
            "wall_s": wall,
            "steps_recorded": summary.steps,
            "real_time_factor": sim_s / wall,
            "mean_score": sum(summary.scores) / len(summary.scores),
        },
    )
    return [emit(fig)]


def closed_loop(cfg, args) -> list[dict[str, Any]]:
    from panoptes.policy.inference import InferenceEngine
    from panoptes.sim.evaluate import EvalConfig, evaluate

    policy, _ = build_policy(cfg)
    engine = InferenceEngine(policy)
    variants = {"engine-async": (engine, True)}
    if args.baseline:
        variants["naive-sync"] = (policy, False)
    records = []
    with tempfile.TemporaryDirectory(prefix="panoptes-bench-eval-") as tmp:
        for name, (pol, asynchronous) in variants.items():
            log(f"sim: closed-loop evaluation, {name}, {args.episodes} episodes of {args.episode_seconds} s")
            e = EvalConfig(
                task=args.task,
                episodes=args.episodes,
                width=args.size,
                height=args.size,
                task_overrides={"episode_seconds": args.episode_seconds},
                out_dir=str(Path(tmp) / name),
                sheets=False,
                mlflow_uri=None,
                asynchronous=asynchronous,
                variant=name,
            )
            start = time.perf_counter()
            result = evaluate(pol, e)
            wall = time.perf_counter() - start
            eps = result["episodes"]
            ticks = sum(ep["stats"]["ticks"] for ep in eps)
            ep_wall = [ep["seconds"] for ep in eps]
            config = config_summary(
                cfg,
                task=args.task,
                size=args.size,
                episode_seconds=args.episode_seconds,
                asynchronous=asynchronous,
                policy=name,
            )
            extra = {
                "wall_s": wall,
                "real_time_factor": sum(ep["stats"]["ticks"] / 30.0 for ep in eps) / sum(ep_wall),
                "chunks": sum(ep["stats"]["chunks"] for ep in eps),
                "mean_inference_s": sum(ep["stats"]["mean_inference_s"] for ep in eps) / len(eps),
                "skipped_actions": sum(ep["stats"]["skipped_actions"] for ep in eps),
            }
            if pol is engine:
                extra["feature_steps_reused"] = engine.stats.steps_reused
                extra["feature_steps_encoded"] = engine.stats.steps_encoded
            fig = Figure(
                bench="sim",
                figure="eval_episodes_per_min",
                variant=name,
                unit="episodes/min",
                samples=[60.0 / s for s in ep_wall],
                config=config,
                extra=extra,
            )
            records.append(emit(fig))
            rate = [ep["stats"]["ticks"] / s for ep, s in zip(eps, ep_wall)]
            fig = Figure(
                bench="sim",
                figure="control_loop_hz",
                variant=name,
                unit="ticks per wall second",
                samples=rate,
                config=config,
                extra={"nominal_hz": 30.0, "ticks": ticks},
            )
            records.append(emit(fig))
    return records
