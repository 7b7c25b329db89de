"""``python -m panoptes.lab.bench.gym``: environment steps per second, one JSON line per figure.

- ``single``: one environment stepped with random actions (one step = one observation period: three
  control ticks of physics, every observed camera rendered, the camera poses from kinematics);
- ``async-2``: two of them in ``gymnasium.vector.AsyncVectorEnv`` (spawned workers), counted in
  environment steps (two per vector step);
- ``collect``: ``panoptes sim collect`` on the same task and render size, in recorded steps per second
  (a recorded step is one observation period too; collection also JPEG-encodes and writes shards).

The environments observe the whole body and the top-down camera by default, the 22 cameras collection
records, so the three rates are comparable. Resets, start-up and worker spawning are not timed. Figures
follow ``panoptes.lab.bench``'s format (median and spread over ``--repeats``, the machine, the config).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from panoptes.lab.bench.common import Figure, emit, log


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m panoptes.lab.bench.gym", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="panoptes/SweepEasy-v0", help="environment id (panoptes.gym.ENVIRONMENTS)")
    p.add_argument("--size", type=int, default=96, help="render side in pixels (square), as sim collect --size")
    p.add_argument("--cameras", default="whole-body", help="observation variant the environments observe")
    p.add_argument("--no-top-down", action="store_true", help="leave the top-down camera out of the observation")
    p.add_argument("--steps", type=int, default=50, help="timed steps per repeat (per environment)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per figure")
    p.add_argument("--collect-episodes", type=int, default=2, help="episodes sim collect writes")
    p.add_argument("--episode-seconds", type=float, default=5.0, help="simulated seconds per collected episode")
    p.add_argument("--skip", default="", help="comma-separated figures to skip: single, async-2, collect")
    p.add_argument("--record", nargs="?", const="docs/results/bench.jsonl", default=None, metavar="FILE.jsonl",
                   help="append this run's figures as result records (default file docs/results/bench.jsonl); "
                        "then run `make results`")  # fmt: skip
    args = p.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.collect_episodes < 1 or not args.episode_seconds > 0:
        p.error("--steps, --repeats and --collect-episodes must be >= 1 and --episode-seconds > 0")
    return args


def env_options(args: argparse.Namespace) -> dict[str, Any]:
    # Long enough that no timed step ends an episode (a reset would be timed with it).
    seconds = (args.steps * args.repeats + 10) / 10.0
    return {"width": args.size, "height": args.size, "cameras": args.cameras, "top_down": not args.no_top_down,
            "episode_seconds": seconds}  # fmt: skip


def single(args: argparse.Namespace) -> dict[str, Any]:
    import gymnasium as gym

    import panoptes.gym  # noqa: F401  registers the ids

    env = gym.make(args.env, **env_options(args))
    try:
        env.action_space.seed(0)
        env.reset(seed=100_000)
        env.step(env.action_space.sample())  # warm-up: the renderer's context is made on the first frame
        rates = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for _ in range(args.steps):
                env.step(env.action_space.sample())
            rates.append(args.steps / (time.perf_counter() - start))
        cameras = len(env.unwrapped.camera_names)
    finally:
        env.close()
    return emit(_figure("single", rates, args, n_cameras=cameras, envs=1))


def vectorised(args: argparse.Namespace, n: int = 2) -> dict[str, Any]:
    import gymnasium as gym

    options = env_options(args)
    env_id = f"panoptes.gym:{args.env}"  # imports panoptes.gym (the registration) in each spawned worker
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(env_id, **options)] * n, context="spawn")
    try:
        envs.action_space.seed(0)
        envs.reset(seed=100_000)
        envs.step(envs.action_space.sample())
        rates = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for _ in range(args.steps):
                envs.step(envs.action_space.sample())
            rates.append(n * args.steps / (time.perf_counter() - start))
        cameras = len(envs.get_attr("camera_names")[0])
    finally:
        envs.close()
    return emit(_figure(f"async-{n}", rates, args, n_cameras=cameras, envs=n))


def collection(args: argparse.Namespace) -> dict[str, Any]:
    import panoptes.gym
    from panoptes.robot.registry import get_robot
    from panoptes.sim.collect import CollectConfig, collect

    task = panoptes.gym.ENVIRONMENTS[args.env]
    rates = []
    for k in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="panoptes-gym-bench-") as tmp:
            cfg = CollectConfig(task=task, episodes=args.collect_episodes, out=str(Path(tmp) / "data"), seed=k,
                                width=args.size, height=args.size, progress=False,
                                task_overrides={"episode_seconds": args.episode_seconds})  # fmt: skip
            summary = collect(cfg)
            rates.append(summary.steps / summary.seconds)
    cameras = len(get_robot(cfg.robot).camera_names)  # collection records every camera of the robot
    return emit(_figure("collect", rates, args, n_cameras=cameras, episodes=args.collect_episodes,
                        episode_seconds=args.episode_seconds))  # fmt: skip


def _figure(variant: str, rates: list[float], args: argparse.Namespace, **config: Any) -> Figure:
    return Figure(
        bench="gym",
        figure="steps_per_s",
        variant=variant,
        unit="observation periods per wall second",
        samples=rates,
        config={"env": args.env, "size": args.size, "cameras": args.cameras, "top_down": not args.no_top_down,
                "steps": args.steps, **config},
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    from panoptes.sim.backend import default_gl

    default_gl()
    args = parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    import panoptes.gym

    if args.env not in panoptes.gym.ENVIRONMENTS:
        known = ", ".join(panoptes.gym.ENVIRONMENTS)
        print(f"unknown environment {args.env!r}; choose one of: {known}", file=sys.stderr)
        return 2
    from panoptes.lab.bench import common, records

    quiet = records.quiet_now() if args.record else None  # before our own work starts
    common.EMITTED = [] if args.record else None
    try:
        figures = {"single": single, "async-2": vectorised, "collect": collection}
        for name, run in figures.items():
            if name not in skip:
                log(f"gym: {name}, {args.repeats} x {args.steps} steps, {args.env} at {args.size}x{args.size}")
                run(args)
        if args.record:
            argv_shown = [a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("--record")]
            argv_shown = [a for a in argv_shown if a != args.record]
            command = " ".join(["python -m panoptes.lab.bench.gym", *argv_shown])
            n = records.append_run(args.record, common.EMITTED, command=command, quiet=quiet)
            log(f"{n} record(s) appended to {args.record} (quiet machine: {quiet})")
    finally:
        common.EMITTED = None
    return 0


if __name__ == "__main__":
    sys.exit(main())
