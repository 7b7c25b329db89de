"""What a pipeline (``make demo``, ``make ablations``) already finished, found on disk, so a second
run skips it and says so, and a half-trained run resumes instead of starting over.

- A training run is *finished* when its folder holds ``summary.json`` (written after the fit) and the
  checkpoint it names, and its ``config.yaml`` is the config this pipeline would train now.
- It is *half-trained* when the config matches and it has a resume point but no summary.
- An evaluation is *finished* when its ``result.json`` exists with the same policy and settings.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import yaml

from panoptes.config import ExperimentConfig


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
