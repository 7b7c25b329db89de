"""``train(cfg)``: the trainer, MLflow logger, checkpoints and EMA for one experiment run."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import yaml

from panoptes import threads
from panoptes.config import ExperimentConfig
from panoptes.errors import on_path
from panoptes.locks import FolderLock
from panoptes.robot.registry import get_robot


@dataclass(kw_only=True)
class TrainResult:
    run_dir: Path
    checkpoint: Path
    metrics: dict[str, float]
    mlflow_run_id: str | None
    mlflow_uri: str | None
    steps: int
    seconds: float


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def make_run_dir(cfg: ExperimentConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(cfg.output_dir) / cfg.name / f"{stamp}-seed{cfg.train.seed}"
    n = 1
    while run_dir.exists():
        run_dir = Path(cfg.output_dir) / cfg.name / f"{stamp}-seed{cfg.train.seed}-{n}"
        n += 1
    with on_path(cfg.output_dir, "create the run folder in (output_dir)"):
        run_dir.mkdir(parents=True)
    return run_dir


RUN_DIR_ENV = "PANOPTES_RUN_DIR"


def launch_rank() -> int:
    """This process's global rank as the launcher set it (torchrun: RANK; Lightning's own launcher and
    clusters: NODE_RANK and LOCAL_RANK); 0 for a single process."""
    if os.environ.get("RANK"):
        return int(os.environ["RANK"])
    node, local = int(os.environ.get("NODE_RANK") or 0), int(os.environ.get("LOCAL_RANK") or 0)
    return local if node == 0 else node * int(os.environ.get("LOCAL_WORLD_SIZE") or 1) + local


def resolve_run_dir(cfg: ExperimentConfig, resume: Path | None = None) -> tuple[Path, bool]:
    """-> (the run folder, whether this process owns it): ``resume`` (a run being continued), else the
    folder ``PANOPTES_RUN_DIR`` names, else (rank 0) a new one. One folder per run, not one per rank:
    rank 0 exports it in ``PANOPTES_RUN_DIR``, which the processes Lightning's DDP launcher starts
    inherit. Set the variable yourself when a scheduler (torchrun, SLURM, several nodes) starts the ranks.

    The variable stays the way to the other ranks: Lightning's launcher starts them by running this
    script again (same arguments, this process's environment), so rank 0's new folder, made after the
    arguments were read, reaches them only through the environment."""
    owner = launch_rank() == 0
    if resume is not None:
        run_dir = resume.resolve()
        os.environ[RUN_DIR_ENV] = str(run_dir)  # for the ranks this process will launch
        return run_dir, owner
    given = os.environ.get(RUN_DIR_ENV)
    if given:
        run_dir = Path(given)
        if owner:
            run_dir.mkdir(parents=True, exist_ok=True)
        return run_dir, owner
    if not owner:  # started without rank 0's folder: do not make a second one, write nothing
        return Path(cfg.output_dir) / cfg.name / f"rank{launch_rank()}-unset-{RUN_DIR_ENV}", False
    run_dir = make_run_dir(cfg)
    os.environ[RUN_DIR_ENV] = str(run_dir.resolve())  # for the ranks this process will launch
    return run_dir, True


def mlflow_logger(cfg: ExperimentConfig, run_dir: Path, tags: dict[str, str] | None = None, run_id: str | None = None):
    from lightning.pytorch.loggers import MLFlowLogger

    t = cfg.tracking
    if not t.uri.startswith(("sqlite:", "http:", "https:", "postgresql:", "mysql:")):
        raise ValueError(
            f"tracking.uri {t.uri!r}: use a database store such as 'sqlite:///mlflow.db' "
            "(mlflow 3 refuses the old ./mlruns file store)"
        )
    return MLFlowLogger(
        experiment_name=t.experiment,
        run_name=t.run_name or f"{cfg.name}-seed{cfg.train.seed}",
        tracking_uri=t.uri,
        tags={
            "panoptes.experiment": cfg.name,
            "panoptes.task": cfg.task,
            "panoptes.run_dir": str(run_dir),
            **(tags or {}),
        },
        log_model=False,
        artifact_location=artifact_location(t.uri),
        run_id=run_id,
    )


def artifact_location(uri: str) -> str | None:
    """Artifacts next to a sqlite store (``<db folder>/mlartifacts``), not in whatever folder we run from."""
    if not uri.startswith("sqlite:///"):
        return None
    return (Path(uri.removeprefix("sqlite:///")).resolve().parent / "mlartifacts").as_uri()


def _kept(safe_cb) -> list[str]:
    if safe_cb.last_saved is None:
        return []
    path, step = safe_cb.last_saved
    return [f"checkpoint {path} (step {step})"]


def train(
    cfg: ExperimentConfig,
    *,
    tags: dict[str, str] | None = None,
    callbacks: list | None = None,
    resume: str | Path | None = None,
) -> TrainResult:
    """Train ``cfg``; ``resume`` (a run folder) continues that run from its newest checkpoint, into the
    same folder and MLflow run (see ``training/resume.py``)."""
    import lightning.pytorch as pl

    from panoptes.training import resume as resuming

    threads.configure(why="training")  # the free cores, unless --threads / OMP_NUM_THREADS chose
    pl.seed_everything(cfg.train.seed, workers=True, verbose=False)
    robot = get_robot(cfg.robot)
    lock, run_dir, owner = None, None, False
    if resume:
        resume = resuming.check_run_dir(Path(resume))
        if launch_rank() == 0:  # before its checkpoint is chosen, its config rewritten or MLflow reopened
            lock = lock_run_dir(resume)
    try:
        resume_from = resuming.resume_point(resume) if resume else None
        run_dir, owner = resolve_run_dir(cfg, resume or None)
        if owner and lock is None:
            lock = lock_run_dir(run_dir)  # held for the whole fit: a --resume of this run meanwhile is refused
        return _train(cfg, robot, run_dir, owner, resume_from, tags=tags, callbacks=callbacks)
    finally:
        if lock is not None:
            lock.release()
        if owner and os.environ.get(RUN_DIR_ENV) == str(run_dir.resolve()):
            del os.environ[RUN_DIR_ENV]  # the next train() in this process is a new run


def system_and_data(cfg: ExperimentConfig, robot):
    """The training system and its datamodule, as every fit builds them: the datamodule's feature cache
    runs the policy's own frozen encoder with the policy's cache jitter, so anything that builds a cache
    ahead of a fit (the matrix, the benchmarks) must build it through here to get the same cache key."""
    from panoptes.data.datamodule import DemoDataModule
    from panoptes.policy.augment import CacheJitter
    from panoptes.training.system import PolicySystem

    system = PolicySystem(cfg, robot)
    return system, DemoDataModule(cfg, robot, encoder=system.policy.encoder, jitter=CacheJitter(cfg.jitter))


def lock_run_dir(run_dir: Path) -> FolderLock:
    """One process trains a run folder: a second (``--resume`` while it runs, or two resumes at once)
    would log every step twice into the same MLflow run and race on its checkpoints."""
    return FolderLock.acquire(
        run_dir,
        busy="{root} is being trained by another process ({holder}); two trainings of one run log every step twice",
        hint="wait for it to finish, or stop it (it saves a checkpoint and says how to continue), "
        "or start a new run without --resume",
    )


def _train(
    cfg: ExperimentConfig,
    robot,
    run_dir: Path,
    owner: bool,
    resume_from: Path | None,
    *,
    tags: dict[str, str] | None,
    callbacks: list | None,
) -> TrainResult:
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import TQDMProgressBar

    from panoptes import signals
    from panoptes.training import resume as resuming
    from panoptes.training import tracking
    from panoptes.training.callbacks import panoptes_callbacks
    from panoptes.training.ema import PowerEMA

    resume = resume_from is not None
    config_file = run_dir / "config.yaml"
    # a resume refused before its checkpoint loads (other shapes) must leave the run's own settings
    previous = config_file.read_text() if owner and resume and config_file.is_file() else None
    if owner:
        with on_path(run_dir, "write config.yaml in"):
            (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))

    system, datamodule = system_and_data(cfg, robot)
    datamodule.setup("fit")
    system.set_stats(datamodule.stats)

    logger, client, run_id = False, None, None
    if cfg.tracking.enabled:
        client = tracking.open_store(cfg.tracking.uri, cfg.tracking.experiment, artifact_location(cfg.tracking.uri))
        tracking.sweep_stale_runs(client, cfg.tracking.experiment)
        run_id = resuming.run_record(run_dir).get("mlflow_run_id") if resume else None
        logger = mlflow_logger(cfg, run_dir, {**(tags or {}), **tracking.owner_tags()}, run_id=run_id)
    ckpt_cb = resuming.WholeModelCheckpoint(
        dirpath=run_dir / "checkpoints", filename="last", save_last=False, save_top_k=1
    )
    safe_cb = resuming.SafePointCheckpoint(run_dir / "checkpoints", cfg.train.checkpoint_every_n_steps)
    cbs: list = [ckpt_cb, safe_cb, *(callbacks or []), *panoptes_callbacks(cfg, run_dir)]
    if cfg.ema.enabled:
        cbs.append(PowerEMA(power=cfg.ema.power, max_decay=cfg.ema.max_decay))
    if cfg.train.progress_bar:
        cbs.append(TQDMProgressBar(refresh_rate=5))
    trainer = pl.Trainer(
        max_epochs=cfg.train.max_epochs,
        max_steps=cfg.train.max_steps,
        max_time=None if cfg.train.max_minutes is None else timedelta(minutes=cfg.train.max_minutes),
        accelerator=cfg.train.accelerator,
        devices=cfg.train.devices,
        strategy=cfg.train.strategy,
        num_nodes=cfg.train.num_nodes,
        precision=cfg.train.precision,
        limit_val_batches=cfg.train.limit_val_batches,
        check_val_every_n_epoch=cfg.train.val_every_n_epochs,
        log_every_n_steps=cfg.train.log_every_n_steps,
        gradient_clip_val=cfg.train.gradient_clip,
        enable_progress_bar=cfg.train.progress_bar,
        enable_model_summary=False,
        logger=logger,
        callbacks=cbs,
        default_root_dir=run_dir,
        deterministic=False,
    )
    if logger:
        if run_id:
            tracking.reopen_run(client, run_id)  # its params were logged when it started
        else:
            logger.log_hyperparams(flatten(cfg.to_dict()))
        if owner:
            resuming.write_run_record(run_dir, mlflow_run_id=logger.run_id, tracking_uri=cfg.tracking.uri)
    t0 = time.perf_counter()
    try:
        with signals.deferred():
            with threads.hold():  # the closed-loop evaluation between epochs keeps the trainer's threads
                trainer.fit(system, datamodule=datamodule, ckpt_path=resume_from)
    except BaseException as e:
        if previous is not None and trainer.global_step == 0:  # nothing was restored or trained
            config_file.write_text(previous)
        stop = signals.pending() or getattr(e, "signum", None)
        if logger:
            why = f"{signals.signal_name(stop)}" if stop else f"{type(e).__name__}: {e}"
            tracking.mark_run(client, logger.run_id, "KILLED" if stop else "FAILED", why)
        if stop:
            raise signals.Interrupted(stop, kept=_kept(safe_cb), resume=f"panoptes train --resume {run_dir}") from None
        raise
    finally:
        signals.clear()
    seconds = time.perf_counter() - t0
    checkpoint = Path(ckpt_cb.best_model_path or ckpt_cb.last_model_path or run_dir / "checkpoints" / "last.ckpt")
    if (
        not checkpoint.exists()
    ):  # ModelCheckpoint saves at epoch ends; a max_steps/max_minutes stop mid-epoch still saves
        resuming.save_whole(trainer, checkpoint)  # the full state
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    metrics["train/steps_per_s"] = trainer.global_step / seconds if seconds > 0 else 0.0
    summary = {"checkpoint": str(checkpoint), "metrics": metrics, "steps": trainer.global_step, "seconds": seconds}
    run_id = None
    if logger:
        run_id = logger.run_id
        client = logger.experiment
        client.set_tag(run_id, "panoptes.checkpoint", str(checkpoint.resolve()))
        client.log_param(run_id, "checkpoint_path", str(checkpoint.resolve()))
        client.log_metric(run_id, "train/steps_per_s", metrics["train/steps_per_s"])
        client.log_artifact(run_id, str(run_dir / "config.yaml"))
        summary["mlflow"] = {"uri": cfg.tracking.uri, "experiment": cfg.tracking.experiment, "run_id": run_id}
    if owner:
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return TrainResult(
        run_dir=run_dir,
        checkpoint=checkpoint,
        metrics=metrics,
        mlflow_run_id=run_id,
        mlflow_uri=cfg.tracking.uri if logger else None,
        steps=trainer.global_step,
        seconds=seconds,
    )
