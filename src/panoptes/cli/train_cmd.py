"""``panoptes train`` and ``panoptes describe``."""

from __future__ import annotations

import argparse
import json

from panoptes import threads


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train an experiment: panoptes train --experiment FILE [key=value ...]")
    p.add_argument(
        "--experiment", default=None, help="experiments/<task>/<variant>.yaml (not needed with --resume RUN_DIR)"
    )
    p.add_argument(
        "--resume",
        default=None,
        metavar="RUN_DIR|last",
        help="continue a stopped run from its newest checkpoint, in the same folder and MLflow run, with "
        "the settings it was started with (its config.yaml) and key=value overrides on top; 'last': the "
        "newest run of --experiment. An --experiment (and --profile) given beside it must resolve to the "
        "run's settings: one that differs is refused, naming each key. A run being trained by another "
        "process is refused, naming its pid",
    )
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
    d.add_argument("--experiment", required=True, help="experiments/<task>/<variant>.yaml")
    d.add_argument("--profile", action="append", default=[], help="a compute profile merged after base.yaml")
    d.add_argument("overrides", nargs="*", help="config overrides such as policy.n_layers=2")
    d.add_argument("--json", action="store_true", help="machine-readable output")
    d.set_defaults(func=run_describe)


def resolve_resume(args: argparse.Namespace):
    """-> (config, run folder or None) for ``panoptes train`` with or without ``--resume``."""
    from pathlib import Path

    from panoptes.config import load_experiment
    from panoptes.errors import ConfigError
    from panoptes.training.resume import check_run_dir, check_same_settings, latest_run

    if args.resume is None:
        if args.experiment is None:
            raise ConfigError("panoptes train needs --experiment FILE (or --resume RUN_DIR to continue a run)")
        return load_experiment(args.experiment, args.overrides, profiles=args.profile), None
    given = None
    if args.experiment is not None:
        given = load_experiment(args.experiment, args.overrides, profiles=args.profile)
    elif args.profile:
        raise ConfigError(
            f"--profile {args.profile[0]} with --resume {args.resume}: a resumed run keeps its own settings; "
            "give a change as key=value instead"
        )
    if args.resume == "last":
        if given is None:
            raise ConfigError("--resume last needs --experiment FILE: the newest run of which experiment?")
        run_dir = latest_run(Path(given.output_dir) / given.name)
    else:
        run_dir = Path(args.resume)
    run_dir = check_run_dir(run_dir)
    # the run's own resolved config; overrides given now (a longer train.max_steps, say) apply on top
    cfg = load_experiment(run_dir / "config.yaml", args.overrides)
    if given is not None:
        check_same_settings(run_dir, cfg, given, args.experiment)
    return cfg, run_dir


def run_train(args: argparse.Namespace) -> int:
    from panoptes.training.fit import train

    cfg, run_dir = resolve_resume(args)
    threads.from_args(args, "training")
    if run_dir is not None:
        print(f"resuming {run_dir}")
    result = train(cfg, resume=run_dir)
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
