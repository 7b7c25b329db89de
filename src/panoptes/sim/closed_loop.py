"""Closed-loop evaluation between training epochs: the simulator's half of ``closed_loop.enabled``.

``ClosedLoopEval`` runs ``panoptes.sim.evaluate.evaluate`` every ``every_n_epochs`` epochs on a few
seeded episodes per scenario, in the training process between epochs, through the same path as
``panoptes sim eval``: it saves the current checkpoint (EMA weights, as deployed), loads it into the
inference engine and rolls it out in the simulator. It logs ``eval/score/<scenario>`` (and their mean,
``eval/score``) to the training run, and keeps ``best-closed-loop.ckpt`` beside ``last.ckpt``: the
checkpoint with the best mean closed-loop score so far. ``closed_loop.json`` in the run folder lists
every evaluation with its cost.

It lives in the simulator's room because it runs the simulator; training, a room below, finds it
through ``panoptes.catalogue.training_callbacks`` (registered here as ``closed-loop``), the way the
config finds tasks, so the import graph keeps pointing one way.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import Callback

from panoptes import catalogue
from panoptes.config import ClosedLoopConfig
from panoptes.training.callbacks import BEST


class ClosedLoopEval(Callback):
    def __init__(self, settings: ClosedLoopConfig, run_dir: str | Path, task: str) -> None:
        from panoptes.sim.scenarios import get_scenario

        for s in settings.scenarios:
            get_scenario(s)  # raises with the known names, before hours of training
        self.settings = settings
        self.task = settings.task or task
        self.run_dir = Path(run_dir)
        self.best_score = -math.inf
        self.best_path: Path | None = None
        self.history: list[dict[str, Any]] = []
        self._resume_history()

    def _resume_history(self) -> None:
        """A resumed run keeps the evaluations made before its stop (and its best score)."""
        try:
            earlier = json.loads((self.run_dir / "closed_loop.json").read_text())
        except (OSError, json.JSONDecodeError):
            return
        self.history = list(earlier.get("history", []))
        if self.history and (self.run_dir / "checkpoints" / BEST).exists():
            self.best_score = float(earlier.get("best_score", -math.inf))
            self.best_path = self.run_dir / "checkpoints" / BEST

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if self.settings.every_n_steps is not None:
            return
        epoch = trainer.current_epoch + 1
        last = trainer.max_epochs is not None and epoch >= trainer.max_epochs
        if epoch % self.settings.every_n_epochs and not last:
            return
        self.evaluate_now(trainer, epoch)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        n, step = self.settings.every_n_steps, trainer.global_step
        if n is None or step % n or any(h["step"] == step for h in self.history):
            return
        self.evaluate_now(trainer, trainer.current_epoch + 1)

    def evaluate_now(self, trainer, epoch: int) -> dict[str, Any]:
        from panoptes.sim.evaluate import EvalConfig, evaluate

        s = self.settings
        ckpt_dir = self.run_dir / "checkpoints"
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        at = f"step{trainer.global_step}" if s.every_n_steps is not None else f"epoch{epoch}"
        candidate = ckpt_dir / f"closed-loop-{at}.ckpt"
        start = time.perf_counter()
        # every rank takes part; EMA weights and the panoptes entry
        trainer.save_checkpoint(candidate, weights_only=False)
        saved = time.perf_counter()
        if not trainer.is_global_zero:
            return {}
        scores: dict[str, float] = {}
        episodes: dict[str, list[dict[str, float]]] = {}
        try:
            for scenario in s.scenarios:
                r = evaluate(
                    str(candidate),
                    EvalConfig(task=self.task, scenario=scenario, episodes=s.episodes, seed=s.seed, width=s.size,
                               height=s.size, task_overrides=dict(s.task_overrides),
                               out_dir=str(self.run_dir / "closed_loop" / at), sheets=False,
                               videos=False, progress=False, variant=at),
                )  # fmt: skip
                scores[scenario] = r["score_mean"]
                episodes[scenario] = [{"seed": e["seed"], "score": e["score"]} for e in r["episodes"]]
            mean = sum(scores.values()) / len(scores)
            is_best = mean >= self.best_score  # a tie goes to the later, longer-trained checkpoint
            if is_best:
                self.best_score = mean
                self.best_path = ckpt_dir / BEST
                shutil.copyfile(candidate, self.best_path)
        finally:
            candidate.unlink(missing_ok=True)
        record = {"epoch": epoch, "step": trainer.global_step, "scores": scores, "episodes": episodes, "score": mean,
                  "best": is_best, "seconds": time.perf_counter() - start,
                  "checkpoint_s": saved - start, "task": self.task, "settings": asdict(s)}  # fmt: skip
        self.history.append(record)
        metrics = {f"eval/score/{k}": v for k, v in scores.items()}
        metrics["eval/score"] = mean
        metrics["eval/seconds"] = record["seconds"]
        if trainer.logger:
            trainer.logger.log_metrics(metrics, step=trainer.global_step)
        import torch

        trainer.callback_metrics.update({k: torch.tensor(v) for k, v in metrics.items()})
        (self.run_dir / "closed_loop.json").write_text(json.dumps(
            {"best_score": self.best_score, "best_checkpoint": str(self.best_path), "history": self.history},
            indent=1))  # fmt: skip
        shown = ", ".join(f"{k} {v:.3f}" for k, v in scores.items())
        print(f"closed-loop eval at epoch {epoch}, step {trainer.global_step}: {shown} ({record['seconds']:.1f} s)"
              + (" - new best" if record["best"] else ""), file=sys.stderr, flush=True)  # fmt: skip
        return record


@catalogue.training_callbacks.register("closed-loop")
def closed_loop_callback(cfg, run_dir: Path) -> ClosedLoopEval:
    """The callback ``train`` adds when ``cfg.closed_loop.enabled``."""
    return ClosedLoopEval(cfg.closed_loop, run_dir, cfg.task)
