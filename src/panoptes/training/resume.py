"""Continuing a run that stopped: its folder, its last checkpoint, its MLflow run.

A run folder (``<output_dir>/<experiment>/<stamp>-seed<k>``) holds ``config.yaml`` (the resolved
config), ``run.json`` (the MLflow run it logs to, written when the fit starts) and ``checkpoints/``.
``SafePointCheckpoint`` writes ``checkpoints/resume.ckpt`` every ``train.checkpoint_every_n_steps``
optimiser steps, at the last batch of every epoch, and when a SIGINT/SIGTERM asks the run to stop; a
SIGKILL therefore loses at most that interval. The file holds everything Lightning restores (weights,
optimiser, LR scheduler, loop counters: global step and epoch), the EMA callback's average and counter,
the loader's position in the epoch plan, and the RNG states, so a resumed run sees the same batches and
draws the same noise as one that was never stopped.
"""

from __future__ import annotations

import json
import logging
import os
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.callbacks import Checkpoint, ModelCheckpoint

from panoptes import signals
from panoptes.errors import ConfigError, MissingFileError, on_path
from panoptes.training.checkpoint import CheckpointError

log = logging.getLogger(__name__)
RUN_RECORD = "run.json"
RESUME_CKPT = "resume.ckpt"


def run_record(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / RUN_RECORD
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path} is not valid JSON ({e}); delete it to resume without the MLflow run") from None


def write_run_record(run_dir: Path, **record: Any) -> None:
    from panoptes.data.writer import atomic_write_text

    atomic_write_text(Path(run_dir) / RUN_RECORD, json.dumps(run_record(run_dir) | record, indent=1))


def checkpoints(run_dir: Path) -> list[Path]:
    """The run's checkpoints, newest first."""
    files = [p for p in (Path(run_dir) / "checkpoints").glob("*.ckpt") if p.is_file()]
    return sorted(files, key=lambda p: p.stat().st_mtime_ns, reverse=True)


def damaged(path: Path) -> str | None:
    """Why a checkpoint file cannot be what it says (truncated, a damaged member), or None. Reads the
    whole zip archive once to check every member's CRC."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        return f"truncated or damaged ({e})"
    return f"damaged (member {bad} fails its CRC check)" if bad else None


def resume_point(run_dir: Path) -> Path:
    """The newest intact checkpoint of a run. A damaged newer one (a resume point cut short by a full
    disk or a crash) is passed over with a warning that names both files."""
    files, passed = checkpoints(run_dir), []
    for path in files:
        why = damaged(path)
        if why is None:
            for skipped, reason in passed:
                log.warning("%s is %s: resuming from the intact %s instead", skipped, reason, path.name)
            return path
        passed.append((path, why))
    raise CheckpointError(
        f"--resume {run_dir}: every checkpoint is damaged ({', '.join(p.name for p in files)})",
        hint="start the run again without --resume",
    )


def latest_run(experiment_dir: Path) -> Path:
    """The newest run folder under ``<output_dir>/<experiment>`` that has a checkpoint."""
    runs = [d for d in Path(experiment_dir).glob("*") if d.is_dir() and checkpoints(d)]
    if not runs:
        raise MissingFileError(
            f"--resume last: no run with a checkpoint under {experiment_dir}",
            hint="start one with `panoptes train --experiment FILE`, or give the run folder to --resume",
        )
    return max(runs, key=lambda d: checkpoints(d)[0].stat().st_mtime_ns)


def check_run_dir(run_dir: Path) -> Path:
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise MissingFileError(
            f"--resume {run_dir}: not a run folder (no config.yaml)",
            hint="give a folder that `panoptes train` printed as 'run dir', or --resume last",
        )
    if not checkpoints(run_dir):
        raise MissingFileError(
            f"--resume {run_dir}: the run has no checkpoint yet (it stopped before its first save); "
            "start it again without --resume"
        )
    return run_dir


def check_same_settings(run_dir: Path, run_cfg, given_cfg, given: str | Path) -> None:
    """A resumed run keeps the settings it was started with (``run_dir/config.yaml``, with the overrides
    given now on top). An experiment file given beside ``--resume`` that would set something else is
    refused with every key that differs, rather than silently ignored."""
    from panoptes.training.fit import flatten

    ours, theirs = flatten(run_cfg.to_dict()), flatten(given_cfg.to_dict())
    differ = [k for k in sorted(ours.keys() | theirs.keys()) if ours.get(k) != theirs.get(k)]
    if not differ:
        return
    shown = "; ".join(f"{k}: {ours.get(k)!r} in the run, {theirs.get(k)!r} in {given}" for k in differ[:4])
    more = f" (and {len(differ) - 4} more)" if len(differ) > 4 else ""
    raise ConfigError(
        f"--resume {run_dir}: {given} differs from the run's own {Path(run_dir) / 'config.yaml'} in "
        f"{len(differ)} key(s): {shown}{more}; a resumed run keeps its own settings",
        hint="to change one for the rest of the run, give it as key=value after --resume "
        "(e.g. train.max_steps=2000); to train with the file's settings, start a new run without --resume",
    )


def save_whole(trainer, path: Path, write: Callable[[Path], None] | None = None) -> None:
    """Save the trainer's full state (or ``write(tmp)``) to a temporary file renamed onto ``path``:
    never a half-written checkpoint. Every rank calls it (the strategy writes on rank 0). A failed
    save (a full or read-only disk) removes the temporary file and names the folder."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with on_path(path.parent, f"save the checkpoint {path.name} in"):
            (write or (lambda p: trainer.save_checkpoint(p, weights_only=False)))(tmp)
            if trainer.is_global_zero:
                os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class WholeModelCheckpoint(ModelCheckpoint):
    """Lightning's ``ModelCheckpoint`` (``last.ckpt`` at epoch ends), written through ``save_whole``:
    Lightning's own save overwrites the file in place, so a full disk would destroy the last one."""

    def _save_checkpoint(self, trainer, filepath: str) -> None:
        save_whole(
            trainer, Path(filepath), lambda tmp: super(WholeModelCheckpoint, self)._save_checkpoint(trainer, str(tmp))
        )
        self._last_checkpoint_saved = filepath


class SafePointCheckpoint(Checkpoint):
    """Saves ``checkpoints/resume.ckpt`` at safe points (after the optimiser step, the EMA update and
    the step counters moved) and turns a pending SIGINT/SIGTERM into ``StopRequested`` after saving.
    A ``Checkpoint`` subclass, so Lightning runs it after the other callbacks (the EMA update first)."""

    def __init__(self, dirpath: Path, every_n_steps: int | None) -> None:
        self.dirpath = Path(dirpath)
        self.every_n_steps = every_n_steps
        self.last_saved: tuple[Path, int] | None = None  # (path, global step)
        self._rng_to_restore: dict[str, Any] | None = None

    def save(self, trainer) -> Path:
        path = self.dirpath / RESUME_CKPT
        save_whole(trainer, path)
        self.last_saved = (path, trainer.global_step)
        return path

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self._rng_to_restore is not None:  # after the loader's iterator drew its base seed
            set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        due = self.every_n_steps and step % self.every_n_steps == 0
        epoch_end = batch_idx + 1 >= trainer.num_training_batches
        stop = signals.pending()
        if due or epoch_end or stop:
            self.save(trainer)
        if stop:
            raise signals.StopRequested(stop)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        stop = signals.pending()
        if stop and trainer.state.fn == "fit":  # the epoch's last step was saved before validation began
            raise signals.StopRequested(stop)

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        # Lightning restores loader states only when it builds the train loader after the restore; it
        # built it earlier here (configure_optimizers asks for the epoch length), so hand the loader's
        # position to the DataModule, which gives it to the loader it builds.
        states = checkpoint.get("loops", {}).get("fit_loop", {}).get("state_dict", {}).get("combined_loader") or []
        datamodule = trainer.datamodule
        if states and datamodule is not None and hasattr(datamodule, "resume_train_at"):
            datamodule.resume_train_at = states[0]

    def state_dict(self) -> dict[str, Any]:
        return {"rng": rng_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._rng_to_restore = state_dict.get("rng")


def rng_state() -> dict[str, Any]:
    """Python, NumPy and torch RNG states as plain types (checkpoints load with ``weights_only``)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": [kind, keys.tolist(), pos, has_gauss, gauss],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
