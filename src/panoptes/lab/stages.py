"""What a pipeline (``make demo``, ``make ablations``) already finished, found on disk, so a second
run skips it and says so, and a half-trained run resumes instead of starting over.

- A training run is *finished* when its folder holds ``summary.json`` (written after the fit) and the
  checkpoint it names, and its ``config.yaml`` is the config this pipeline would train now.
- It is *half-trained* when the config matches and it has a resume point but no summary.
- An evaluation is *finished* when its ``result.json`` exists with the same policy and settings.

``train_or_reuse`` and ``evaluate_or_reuse`` are the stages both pipelines run; they share them through
this module, not through each other.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import yaml

from panoptes.config import ExperimentConfig

# Executed-target noise while collecting (sim/collect.py, DART). The sweep-easy expert still scores 0.96
# on 6 seeds at 0.04 rad (1.00 at 0.03, 0.81 at 0.05): a policy's errors of a few hundredths of a radian
# at joints 0 and 2 lift the flat body, and demonstrations without such states never show the way back.
DEMO_ACTION_NOISE = 0.04


def _same_config(run_dir: Path, cfg: ExperimentConfig) -> bool:
    try:
        return yaml.safe_load((run_dir / "config.yaml").read_text()) == cfg.to_dict()
    except (OSError, yaml.YAMLError):
        return False


def _runs(cfg: ExperimentConfig) -> list[Path]:
    """Run folders of ``cfg``'s experiment trained with this very config, newest first."""
    root = Path(cfg.output_dir) / cfg.name
    runs = [d for d in root.glob("*") if d.is_dir() and _same_config(d, cfg)] if root.is_dir() else []
    return sorted(runs, key=lambda d: d.stat().st_mtime_ns, reverse=True)


def finished_run(cfg: ExperimentConfig) -> dict[str, Any] | None:
    """The ``summary.json`` (plus ``run_dir``) of a finished run of exactly this config, or None."""
    for run_dir in _runs(cfg):
        path = run_dir / "summary.json"
        if not path.is_file():
            continue
        try:
            summary = json.loads(path.read_text())
        except json.JSONDecodeError:
            continue
        if Path(summary.get("checkpoint", "")).is_file():
            return {**summary, "run_dir": str(run_dir)}
    return None


def unfinished_run(cfg: ExperimentConfig) -> Path | None:
    """A run of exactly this config that stopped with a checkpoint before it finished, or None."""
    from panoptes.training.resume import checkpoints

    for run_dir in _runs(cfg):
        if not (run_dir / "summary.json").exists() and checkpoints(run_dir):
            return run_dir
    return None


def finished_eval(spec: str, cfg: Any, variant: str) -> dict[str, Any] | None:
    """The ``result.json`` of an evaluation of ``spec`` with exactly ``cfg`` (an ``EvalConfig``)."""
    from panoptes.sim.evaluate import result_dir

    path = result_dir(cfg, variant) / "result.json"
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    wanted = json.loads(json.dumps(asdict(cfg)))
    if result.get("policy") != spec or result.get("config") != wanted:
        return None
    return {**result, "json": str(path)}


def train_or_reuse(cfg, **kwargs):
    """``train(cfg)``, unless a run of exactly this config finished (reused) or stopped half-way
    (resumed); says which."""
    from panoptes.training.fit import TrainResult, train

    done = finished_run(cfg)
    if done is not None:
        print(f"training already finished in {done['run_dir']}: reusing {done['checkpoint']} (skipped)")
        return TrainResult(run_dir=Path(done["run_dir"]), checkpoint=Path(done["checkpoint"]), metrics=done["metrics"],
                           mlflow_run_id=done.get("mlflow", {}).get("run_id"), mlflow_uri=done.get("mlflow", {}).get("uri"),
                           steps=done["steps"], seconds=done["seconds"])  # fmt: skip
    half = unfinished_run(cfg)
    if half is not None:
        print(f"resuming the half-trained run {half}")
    return train(cfg, resume=half, **kwargs)


def evaluate_or_reuse(spec: str, cfg) -> dict:
    from panoptes.sim.evaluate import evaluate

    done = finished_eval(spec, cfg, cfg.variant)
    if done is not None:
        print(f"  {cfg.scenario:<16} {cfg.variant:<12} already evaluated: {done['json']} (skipped)")
        return done
    return evaluate(spec, cfg)
