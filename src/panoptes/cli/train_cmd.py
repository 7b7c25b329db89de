"""``panoptes train`` and ``panoptes describe``."""

from __future__ import annotations

import argparse
import json

from panoptes import threads


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train an experiment: panoptes train --experiment FILE [key=value ...]")
    p.add_argument("--experiment", required=True, help="experiments/<task>/<variant>.yaml")
    p.add_argument(
        "--profile",
        action="append",
        default=[],
        help="a compute profile merged after base.yaml, e.g. experiments/cpu.yaml",
    )
    p.add_argument("overrides", nargs="*", help="config overrides such as data.path=data/sweep train.max_steps=100")
    threads.add_argument(p)
    p.set_defaults(func=run_train)

    d = sub.add_parser("describe", help="the model an experiment builds: parameters, memory tokens, action shape")
    d.add_argument("--experiment", required=True)
    d.add_argument("--profile", action="append", default=[])
    d.add_argument("overrides", nargs="*")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=run_describe)


def run_train(args: argparse.Namespace) -> int:
    from panoptes.config import load_experiment
    from panoptes.training.fit import train

    cfg = load_experiment(args.experiment, args.overrides, profiles=args.profile)
    threads.from_args(args, "training")
    result = train(cfg)
    print(f"checkpoint: {result.checkpoint}")
    print(f"run dir:    {result.run_dir}")
    if result.mlflow_run_id:
        print(f"mlflow:     run {result.mlflow_run_id} in {result.mlflow_uri} (experiment '{cfg.tracking.experiment}')")
        print(f"            mlflow ui --backend-store-uri {result.mlflow_uri} --host 127.0.0.1")
    for k in sorted(result.metrics):
        print(f"  {k} = {result.metrics[k]:.5g}")
    return 0


def describe(cfg) -> dict:
    """Build the policy (random encoder weights: only the shapes matter) and summarise it."""
    from panoptes.policy.model import WholeBodyPolicy
    from panoptes.robot.registry import get_robot

    cfg.encoder.weights = "random"
    robot = get_robot(cfg.robot)
    policy = WholeBodyPolicy(cfg, robot)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    return {
        "experiment": cfg.name,
        "task": cfg.task,
        "encoder": cfg.encoder.name,
        "encoder_frozen": cfg.encoder.frozen,
        "observation": cfg.observation.variant,
        "cameras": list(policy.camera_names),
        "pose_encoding": cfg.pose.name,
        "blink": {"p": cfg.blink.p, "mode": cfg.blink.mode.value},
        "params_trainable": trainable,
        "params_frozen": frozen,
        "cond_tokens": policy.n_cond_tokens,
        "action_shape": [policy.T_p, policy.n_joints],
        "T_o": policy.T_o,
        "T_a": policy.T_a,
        "decoder": {k: getattr(cfg.policy, k) for k in ("n_layers", "d_model", "n_heads", "d_ff")},
    }


def run_describe(args: argparse.Namespace) -> int:
    from panoptes.config import load_experiment

    info = describe(load_experiment(args.experiment, args.overrides, profiles=args.profile))
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        for k, v in info.items():
            print(f"{k}: {v}")
    return 0
