"""Lightning callbacks of panoptes' own: one line per epoch for logs; and how ``train`` finds the
closed-loop evaluation between epochs (``panoptes.sim.closed_loop``, a room above, registered in
``panoptes.catalogue.training_callbacks``).

``EpochLine`` prints the epoch's training and validation loss, the optimiser steps per second and the
expected time left, one line per epoch, where a progress bar cannot draw (a log file, CI).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TextIO

from lightning.pytorch.callbacks import Callback

from panoptes import catalogue, threads
from panoptes.progress import format_seconds

BEST = "best-closed-loop.ckpt"


class EpochLine(Callback):
    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self._fit_start = 0.0
        self._epoch_start = self._last_batch = 0.0
        self._epoch_step0 = 0

    def on_train_start(self, trainer, pl_module) -> None:
        self._fit_start = time.perf_counter()

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._epoch_start = self._last_batch = time.perf_counter()
        self._epoch_step0 = trainer.global_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._last_batch = time.perf_counter()  # steps/s counts training, not validation or closed-loop eval

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if not trainer.is_global_zero:
            return
        now = time.perf_counter()
        steps = trainer.global_step - self._epoch_step0
        busy = self._last_batch - self._epoch_start
        rate = steps / busy if busy > 0 else 0.0
        m = trainer.callback_metrics
        parts = [f"epoch {trainer.current_epoch + 1}/{trainer.max_epochs}", f"step {trainer.global_step}"]
        # not a key: display labels
        for key, label in (("train/loss_epoch", "loss"), ("val/loss", "val loss"), ("eval/score", "closed-loop")):
            if key in m:
                parts.append(f"{label} {float(m[key]):.4f}")
        parts.append(f"{rate:.2f} steps/s")
        left = self._time_left(trainer, now)
        if left is not None:
            parts.append(f"{format_seconds(left)} left")
        self.stream.write("  ".join(parts) + "\n")
        self.stream.flush()

    def _time_left(self, trainer, now: float) -> float | None:
        done = trainer.current_epoch + 1
        elapsed = now - self._fit_start
        estimates = []
        if trainer.max_epochs and trainer.max_epochs > 0:
            estimates.append(elapsed / done * (trainer.max_epochs - done))
        if trainer.max_steps and trainer.max_steps > 0 and trainer.global_step:
            estimates.append(elapsed / trainer.global_step * (trainer.max_steps - trainer.global_step))
        return min(estimates) if estimates else None


class FollowTheLoad(Callback):
    """After every training batch, ``panoptes.threads.govern()``: fewer torch threads at once when
    another process takes a core, more again when it gives the core back (a free-core choice only;
    ``--threads`` and ``OMP_NUM_THREADS`` stay)."""

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        threads.govern()


def panoptes_callbacks(cfg, run_dir: Path, stream: TextIO | None = None) -> list[Callback]:
    """The callbacks ``train`` adds from the config: the thread count that follows the load (always),
    closed-loop evaluation when ``closed_loop.enabled``, and the per-epoch line when there is no terminal to draw a progress bar on (or no bar)."""
    out: list[Callback] = [FollowTheLoad()]
    if cfg.closed_loop.enabled:
        out.append(catalogue.training_callbacks.get("closed-loop")(cfg, run_dir))
    stream = stream or sys.stderr
    if not cfg.train.progress_bar or not stream.isatty():
        out.append(EpochLine(stream))  # after ClosedLoopEval: its line shows the epoch's score
    return out
