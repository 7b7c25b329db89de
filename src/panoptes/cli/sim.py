"""``panoptes sim collect`` and ``panoptes sim eval``."""

from __future__ import annotations

import argparse
import json
import sys

import yaml

from panoptes import threads
from panoptes.cli.serve_cmd import policy_choice, serve_arguments
from panoptes.errors import ConfigError
from panoptes.signals import exit_code, signal_name


def register(subparsers) -> None:
    sim = subparsers.add_parser("sim", help="simulated RoboPanoptes: collect demonstrations, evaluate policies")
    sub = sim.add_subparsers(dest="sim_command", required=True)

    c = sub.add_parser("collect", help="scripted-expert demonstrations, written as shards")
    c.add_argument("--task", default="sweep", help="task name (see `panoptes.catalogue.tasks`)")
    c.add_argument("--episodes", type=int, default=10, help="episodes to simulate (added to what the folder holds)")
    c.add_argument("--out", required=True, help="dataset folder (appended to when it exists)")
    c.add_argument("--seed", type=int, default=0, help="episode k uses seed + k")
    c.add_argument("--size", type=int, default=96, help="render side in pixels (square)")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="task option, e.g. n_blocks=8")
    c.add_argument("--min-score", type=float, default=None, help="discard expert episodes scoring below this")
    c.add_argument("--workers", type=int, default=1, help="processes simulating episodes (one per core)")
    c.add_argument("--action-noise", type=float, default=0.0, metavar="RAD",
                   help="perturb the executed targets (DART); the recorded action stays the expert's")  # fmt: skip
    c.add_argument("--episode-timeout", type=float, default=None, metavar="S",
                   help="with --workers: longest wait for one episode (default: 300 s + 30 x its length)")  # fmt: skip
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    threads.add_argument(c)
    c.set_defaults(func=_collect)

    e = sub.add_parser("eval", help="closed-loop rollouts of a policy under a scenario")
    e.add_argument("--checkpoint", help="checkpoint path, or `expert` / `do-nothing` for the reference rows")
    serve_arguments(e)
    e.add_argument("--task", default="sweep", help="task name (see `panoptes list`)")
    e.add_argument("--scenario", default="nominal", help="nominal, camera-dropout, camera-latency, unseen-colours, ...")
    e.add_argument("--episodes", type=int, default=10, help="rollouts")
    e.add_argument(
        "--seed", type=int, default=100_000, help="rollout k uses seed + k (held out from collection's seeds)"
    )
    e.add_argument("--size", type=int, default=96, help="render side in pixels (square)")
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="task option")
    e.add_argument("--out", default="outputs/eval", help="folder for result JSON and contact sheets")
    e.add_argument("--mlflow-uri", default="sqlite:///mlflow.db", help="MLflow store for the results ('' for none)")
    e.add_argument("--experiment", default="panoptes-eval", help="MLflow experiment (what `panoptes report` reads)")
    e.add_argument("--variant", default=None, help="row label in reports (default: the checkpoint's experiment name)")
    e.add_argument("--T-a", dest="T_a", type=int, default=None, help="executed actions per chunk")
    e.add_argument("--async", dest="asynchronous", action="store_true", help="inference beside execution")
    e.add_argument(
        "--precision", choices=("auto", "fp32", "bf16"), default="auto",
        help="the inference engine's precision (auto: bf16 only where the CPU has AMX, or on CUDA)",
    )  # fmt: skip
    e.add_argument("--no-sheets", action="store_true", help="no contact-sheet images")
    e.add_argument("--video-episodes", default="all", choices=["all", "extremes"],
                   help="which episodes keep their video: all, or only the best and the worst (the others' "
                        "frames are dropped undrawn)")  # fmt: skip
    threads.add_argument(e)
    e.set_defaults(func=_eval)


def parse_sets(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. n_blocks=8")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def _collect(args: argparse.Namespace) -> int:
    from panoptes.sim.backend import default_gl

    default_gl()  # first: later imports (pytorch-kinematics) import mujoco
    from panoptes.sim.collect import CollectConfig, collect

    cfg = CollectConfig(
        task=args.task, episodes=args.episodes, out=args.out, seed=args.seed, width=args.size, height=args.size,
        task_overrides=parse_sets(args.set), min_score=args.min_score, progress=not args.no_progress,
        workers=args.workers, action_noise=args.action_noise, episode_timeout_s=args.episode_timeout,
    )  # fmt: skip
    threads.from_args(args, "collection")
    s = collect(cfg)
    what = "interrupted: kept" if s.interrupted else "wrote"
    print(
        f"{what} {s.committed} episode(s), {s.steps} steps, to {args.out}; discarded {s.discarded}; "
        f"expert score {sum(s.scores) / max(len(s.scores), 1):.3f}; {s.episodes_per_minute:.1f} episodes/min"
    )
    if not s.interrupted:
        return 0
    done = s.committed + s.discarded
    print(
        f"stopped by {signal_name(s.signum)}; the committed episodes are kept. Collect the rest with: "
        f"panoptes sim collect --out {args.out} --task {args.task} --seed {args.seed + done} "
        f"--episodes {args.episodes - done} (and the same options)",
        file=sys.stderr,
    )
    return exit_code(s.signum)


def _eval(args: argparse.Namespace) -> int:
    from panoptes.sim.backend import default_gl

    default_gl()
    from panoptes.sim.evaluate import EvalConfig, evaluate

    spec = policy_choice(args)
    cfg = EvalConfig(
        task=args.task, scenario=args.scenario, episodes=args.episodes, seed=args.seed, width=args.size,
        height=args.size, task_overrides=parse_sets(args.set), out_dir=args.out, mlflow_uri=args.mlflow_uri,
        experiment=args.experiment, variant=args.variant, T_a=args.T_a, asynchronous=args.asynchronous,
        sheets=not args.no_sheets, video_episodes=args.video_episodes, precision=args.precision, policy_server=args.policy_server,
        token_file=args.token_file, policy_timeout_s=args.policy_timeout,
    )  # fmt: skip
    threads.from_args(args, "evaluation")
    r = evaluate(spec, cfg)
    json.dump({k: r[k] for k in ("task", "scenario", "variant", "score_mean", "score_std", "success_rate", "json")},
              sys.stdout, indent=1)  # fmt: skip
    print()
    return 0
