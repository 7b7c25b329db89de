"""``make ablations TASK=sweep SEEDS="0 1 2"``: the paper's variants for one task, trained and evaluated.

For each variant (whole_body, top_down, head, neck, resnet_scratch, no_pose, no_blink for sweep) and
each seed: train ``experiments/<task>/<variant>.yaml`` under the cpu compute profile, then evaluate the
checkpoint closed-loop on each scenario. On this 2-core CPU every training run gets the same
wall-clock budget (``--minutes``, Lightning's Timer; the cpu profile's epoch cap still applies), so
the variants are compared at equal compute, and the sweep matrix runs on the ``sweep-easy`` scene by
default (the demo's scene: 8 blocks, no shelf); ``--sim-task sweep`` runs the paper's 24-block scene.
Training runs go to the MLflow experiment
``panoptes-ablations-<task>``, evaluations to ``panoptes-eval`` (tagged with variant and seed), where
``panoptes report`` groups them: mean and spread over seeds per variant and scenario, with the expert
and do-nothing reference rows.

Run again, it continues: finished (variant, seed) cells and evaluations are found on disk and skipped
(said so), a half-trained cell resumes (see ``panoptes.demo.train_or_reuse``). SIGINT/SIGTERM stop it
with what was kept and exit 130/143.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from panoptes.demo import DEMO_ACTION_NOISE, evaluate_or_reuse, train_or_reuse
from panoptes.errors import ConfigError
from panoptes.signals import exit_code, signal_name

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"
DEFAULT_SIM_TASK = {"sweep": "sweep-easy"}  # what trains to a working policy in minutes on 2 cores
# Under the cpu profile, a variant that trains its encoder on raw frames (no feature cache) gets a
# smaller batch: 64 windows x 42 frames through a ResNet-34 would need tens of GB of activations.
CPU_PROFILE_ADJUST = {"resnet_scratch": ["data.batch_size=8"]}
VARIANTS = {
    "sweep": ["whole_body", "top_down", "head", "neck", "resnet_scratch", "no_pose", "no_blink"],
    "unbox": ["whole_body", "top_down", "head", "no_pose", "no_blink"],
    "stow": ["whole_body", "top_down", "head", "no_pose", "no_blink"],
}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m panoptes.ablations", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="sweep", choices=sorted(VARIANTS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--variants", nargs="+", default=None, help="a subset of the task's variants")
    p.add_argument("--sim-task", default=None, help="simulator task (default: sweep-easy for sweep, else the task)")
    p.add_argument("--episodes", type=int, default=16, help="demonstrations to collect when the dataset is missing")
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--minutes", type=float, default=5.0, help="wall-clock training budget per run (0: none)")
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    p.add_argument("--episode-seconds", type=float, default=None, help="shorter sim episodes (tests)")
    p.add_argument("--action-noise", type=float, default=DEMO_ACTION_NOISE, help="DART noise while collecting (rad)")
    p.add_argument("--scenarios", nargs="+", default=["nominal", "camera-dropout"])
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--profile", default=str(EXPERIMENTS / "cpu.yaml"))
    p.add_argument("--mlflow-uri", default="sqlite:///mlflow.db")
    p.add_argument("--out", default="outputs/ablations")
    p.add_argument("--data", default=None, help="dataset folder (default data/ablations-<sim task>)")
    p.add_argument("overrides", nargs="*", help="training overrides for every run, e.g. train.max_epochs=5")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from panoptes.config import load_experiment
    from panoptes.sim.collect import CollectConfig, collect
    from panoptes.sim.evaluate import DO_NOTHING, EXPERT, EvalConfig

    sim_task = args.sim_task or DEFAULT_SIM_TASK.get(args.task, args.task)
    variants = args.variants or VARIANTS[args.task]
    unknown = sorted(set(variants) - set(VARIANTS[args.task]))
    if unknown:
        raise ConfigError(f"unknown variant(s) {unknown} for {args.task}; known: {VARIANTS[args.task]}")
    task_overrides = {} if args.episode_seconds is None else {"episode_seconds": args.episode_seconds}
    data = Path(args.data) if args.data else Path("data") / f"ablations-{sim_task}"
    if not (data / "manifest.json").exists():
        print(f"collecting {args.episodes} {sim_task} demonstrations into {data}")
        summary = collect(
            CollectConfig(task=sim_task, episodes=args.episodes, out=str(data), width=args.size, height=args.size,
                          workers=args.workers, task_overrides=task_overrides, action_noise=args.action_noise)
        )  # fmt: skip
        if summary.interrupted:
            print(f"stopped by {signal_name(summary.signum)} during collection: the {summary.committed} completed "
                  f"episode(s) are kept in {data}; delete the folder or collect the rest into it", file=sys.stderr)  # fmt: skip
            return exit_code(summary.signum)

    def run_eval(spec: str, label: str, scenario: str, seed: int | None) -> None:
        r = evaluate_or_reuse(
            spec,
            EvalConfig(task=sim_task, scenario=scenario, episodes=args.eval_episodes, width=args.size,
                       height=args.size, task_overrides=task_overrides, out_dir=str(Path(args.out) / "eval" / f"seed{seed}"),
                       mlflow_uri=args.mlflow_uri, experiment="panoptes-eval", variant=label,
                       tags={} if seed is None else {"panoptes.train_seed": str(seed)}),
        )  # fmt: skip
        print(f"  {label:<16} seed {seed}  {scenario:<16} score {r['score_mean']:.3f}")

    for scenario in args.scenarios:
        for ref in (EXPERT, DO_NOTHING):
            run_eval(ref, ref, scenario, None)
    budget = [f"train.max_minutes={args.minutes}"] if args.minutes > 0 else []
    adjust = CPU_PROFILE_ADJUST if Path(args.profile).resolve() == (EXPERIMENTS / "cpu.yaml").resolve() else {}
    for variant in variants:
        for seed in args.seeds:
            cfg = load_experiment(
                EXPERIMENTS / args.task / f"{variant}.yaml",
                [f"task={sim_task}", f"data.path={data}", f"train.seed={seed}", f"tracking.uri={args.mlflow_uri}",
                 f"tracking.experiment=panoptes-ablations-{args.task}", f"output_dir={args.out}/runs",
                 "train.progress_bar=false", *budget, *adjust.get(variant, []), *args.overrides],
                profiles=[args.profile],
            )  # fmt: skip
            result = train_or_reuse(cfg, tags={"panoptes.variant": variant, "panoptes.seed": str(seed)})
            print(f"{variant} seed {seed}: {result.checkpoint}")
            for scenario in args.scenarios:
                run_eval(str(result.checkpoint), variant, scenario, seed)
    print("\nnext: panoptes report   (reads the 'panoptes-eval' runs from", args.mlflow_uri + ")")
    return 0


if __name__ == "__main__":
    from panoptes.cli.main import run_guarded

    sys.exit(run_guarded(main))
