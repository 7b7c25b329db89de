"""``make demo``: the main job on the embedded default robot, the simulator.

Collect scripted-expert sweep demonstrations -> train the ``cpu`` whole-body experiment (frozen
EfficientNet-Lite0 features, cached once) -> evaluate the checkpoint closed-loop on the nominal and
camera-dropout scenarios beside the expert and do-nothing reference rows -> print the table and where
the MLflow runs and the checkpoint are.

Every stage's size can be changed from the command line (``python -m panoptes.lab.demo --help``); the
defaults are what the README's measured figures used.

Run again, it continues where it stopped: the collected episodes are reused, a finished training run
of the same config is reused and a half-trained one resumes (``panoptes.lab.stages``), and finished
evaluations are read back, each said so. SIGINT/SIGTERM stop it with what was kept and exit 130/143.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from panoptes.lab.stages import DEMO_ACTION_NOISE, evaluate_or_reuse, train_or_reuse
from panoptes.signals import exit_code, signal_name

EXPERIMENT = Path(__file__).resolve().parents[3] / "experiments" / "sweep" / "cpu.yaml"
# Closed-loop evaluation while training (sim/closed_loop.py): 2 seeded nominal episodes after epochs 15,
# 30 and 45; the final evaluation then uses the checkpoint that scored best (ties: the later one).
CLOSED_LOOP = ["closed_loop.enabled=true", "closed_loop.every_n_epochs=15", "closed_loop.episodes=2"]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m panoptes.lab.demo", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="sweep-easy", help="sim task for collection and evaluation")
    p.add_argument("--episodes", type=int, default=16, help="demonstrations to collect")
    p.add_argument("--eval-episodes", type=int, default=2, help="rollouts per scenario and row")
    p.add_argument("--size", type=int, default=96, help="render side in pixels")
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    p.add_argument("--action-noise", type=float, default=DEMO_ACTION_NOISE, metavar="RAD",
                   help="DART perturbation of the executed targets during collection (0: none)")  # fmt: skip
    p.add_argument("--experiment", default=str(EXPERIMENT))
    p.add_argument("--data", default="data/demo-sweep")
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--mlflow-uri", default="sqlite:///mlflow.db")
    p.add_argument("--scenarios", nargs="+", default=["nominal", "camera-dropout"])
    p.add_argument("overrides", nargs="*", help="training overrides, e.g. train.max_epochs=10")
    return p.parse_args(argv)


def stage(name: str) -> float:
    print(f"\n=== {name} " + "=" * max(0, 70 - len(name)), flush=True)
    return time.perf_counter()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from panoptes.sim.backend import default_gl

    default_gl()  # first: later imports (pytorch-kinematics) import mujoco
    from panoptes.config import load_experiment
    from panoptes.data.writer import read_manifest
    from panoptes.sim.collect import CollectConfig, collect
    from panoptes.sim.evaluate import DO_NOTHING, EXPERT, EvalConfig

    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    t = stage(f"1/3 collect {args.episodes} expert demonstrations ({args.task}, {args.size}x{args.size})")
    have = 0
    if (Path(args.data) / "manifest.json").exists():
        manifest = read_manifest(args.data)
        have = manifest["n_episodes"]
        wanted = {"task": args.task, "action_noise": args.action_noise, "render": [args.size, args.size]}
        for e in manifest["episodes"]:
            got = {k: e.get("info", {}).get(k, 0.0 if k == "action_noise" else None) for k in wanted}
            if got != wanted:
                print(f"{args.data} holds episodes collected with {got}, this demo collects {wanted}: delete the "
                      "folder or pass --data to another one", file=sys.stderr)  # fmt: skip
                return 2
    if have < args.episodes:
        summary = collect(
            CollectConfig(task=args.task, episodes=args.episodes - have, out=args.data, seed=have,
                          width=args.size, height=args.size, workers=args.workers, action_noise=args.action_noise)
        )  # fmt: skip
        if summary.interrupted:
            print(f"stopped by {signal_name(summary.signum)} during collection: the {summary.committed} completed "
                  "episode(s) are kept; run the demo again to continue", file=sys.stderr)  # fmt: skip
            return exit_code(summary.signum)
        print(f"collected {summary.committed} episodes, {summary.episodes_per_minute:.1f} episodes/min")
    else:
        print(f"{args.data} already holds {have} episodes; reusing them")
    timings["collect_s"] = time.perf_counter() - t

    t = stage("2/3 train the cpu whole-body experiment")
    cfg = load_experiment(
        args.experiment,
        [f"task={args.task}", f"data.path={args.data}", f"tracking.uri={args.mlflow_uri}",
         "tracking.experiment=panoptes-demo", *CLOSED_LOOP, *args.overrides],
    )  # fmt: skip
    result = train_or_reuse(cfg)
    timings["train_s"] = time.perf_counter() - t
    print(
        f"checkpoint: {result.checkpoint}  ({result.steps} steps, {result.metrics.get('train/steps_per_s', 0):.2f} steps/s)"
    )

    best = result.checkpoint.parent / "best-closed-loop.ckpt"
    evaluated = best if best.exists() else result.checkpoint
    policy_label = f"{cfg.name} ({evaluated.stem})"
    t = stage(f"3/3 evaluate closed-loop: policy ({evaluated.name}), expert (upper bound), do-nothing (lower bound)")
    rows = []
    for scenario in args.scenarios:
        for spec, label in ((str(evaluated), policy_label), (EXPERT, EXPERT), (DO_NOTHING, DO_NOTHING)):
            r = evaluate_or_reuse(
                spec,
                EvalConfig(task=args.task, scenario=scenario, episodes=args.eval_episodes, width=args.size,
                           height=args.size, out_dir=str(Path(args.out) / "eval"), mlflow_uri=args.mlflow_uri,
                           experiment="panoptes-demo-eval", variant=label),
            )  # fmt: skip
            rows.append(r)
            print(f"  {scenario:<16} {label:<12} score {r['score_mean']:.3f} ± {r['score_std']:.3f}")
    timings["eval_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start

    print_table(rows, args.scenarios)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "timings": timings,
        "checkpoint": str(result.checkpoint),
        "evaluated_checkpoint": str(evaluated),
        "mlflow": {
            "uri": args.mlflow_uri,
            "train_run": result.mlflow_run_id,
            "experiments": ["panoptes-demo", "panoptes-demo-eval"],
        },
        "results": [
            {k: r[k] for k in ("task", "scenario", "variant", "score_mean", "score_std", "success_rate", "json")}
            for r in rows
        ],
        "train_metrics": result.metrics,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\ncheckpoint:   {evaluated}  (the one evaluated above)")
    print(
        f"MLflow:       {args.mlflow_uri}, experiments 'panoptes-demo' (training run {result.mlflow_run_id}) and 'panoptes-demo-eval'"
    )
    print("              look at them with: make mlflow-ui   (http://127.0.0.1:5000)")
    print(f"videos, contact sheets and result JSON: {Path(args.out) / 'eval'}")
    print(f"summary:      {out / 'summary.json'}")
    print("wall time:    " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items()))
    print(f"report page:  {write_page(args.mlflow_uri, out)}")
    return 0


def write_page(uri: str, out: Path) -> Path:
    """The HTML report of the demo's evaluations; opened in headless Chromium when it is installed."""
    import shutil

    from panoptes.report.html import browser_check, write_html

    page = write_html(uri, "panoptes-demo-eval", out / "report.html")
    if shutil.which("chromium"):
        seen = browser_check(page, out / "report.png")
        print(
            f"chromium:     {seen['videos_ok']} of {seen['videos']} videos decodable; screenshot {seen['screenshot']}"
        )
    return page.resolve()


def print_table(rows: list[dict], scenarios: list[str]) -> None:
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    by = {(r["variant"], r["scenario"]): r for r in rows}
    print("\n| policy | " + " | ".join(scenarios) + " |")
    print("|---|" + "---|" * len(scenarios))
    for v in variants:
        cells = [
            f"{by[(v, s)]['score_mean']:.3f} ± {by[(v, s)]['score_std']:.3f}" if (v, s) in by else "-"
            for s in scenarios
        ]
        print(f"| {v} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    from panoptes.guard import run_guarded

    sys.exit(run_guarded(main))
