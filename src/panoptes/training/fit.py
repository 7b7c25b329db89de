"""``train(cfg)``: the trainer, MLflow logger, checkpoints and EMA for one experiment run."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from panoptes.config import ExperimentConfig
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
    run_dir.mkdir(parents=True)
    return run_dir


def mlflow_logger(cfg: ExperimentConfig, run_dir: Path, tags: dict[str, str] | None = None):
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
    )


def artifact_location(uri: str) -> str | None:
    """Artifacts next to a sqlite store (``<db folder>/mlartifacts``), not in whatever folder we run from."""
    if not uri.startswith("sqlite:///"):
        return None
    return (Path(uri.removeprefix("sqlite:///")).resolve().parent / "mlartifacts").as_uri()


def train(cfg: ExperimentConfig, *, tags: dict[str, str] | None = None, callbacks: list | None = None) -> TrainResult:
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar

    from panoptes.data.datamodule import DemoDataModule
    from panoptes.training.ema import PowerEMA
    from panoptes.training.system import PolicySystem

    pl.seed_everything(cfg.train.seed, workers=True, verbose=False)
    robot = get_robot(cfg.robot)
    run_dir = make_run_dir(cfg)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))

    system = PolicySystem(cfg, robot)
    datamodule = DemoDataModule(cfg, robot, encoder=system.policy.encoder)
    datamodule.setup("fit")
    system.set_stats(datamodule.stats)

    logger = mlflow_logger(cfg, run_dir, tags) if cfg.tracking.enabled else False
    ckpt_cb = ModelCheckpoint(dirpath=run_dir / "checkpoints", filename="last", save_last=False, save_top_k=1)
    cbs: list = [ckpt_cb, *(callbacks or [])]
    if cfg.ema.enabled:
        cbs.append(PowerEMA(power=cfg.ema.power, max_decay=cfg.ema.max_decay))
    if cfg.train.progress_bar:
        cbs.append(TQDMProgressBar(refresh_rate=5))
    trainer = pl.Trainer(
        max_epochs=cfg.train.max_epochs,
        max_steps=cfg.train.max_steps,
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
        logger.log_hyperparams(flatten(cfg.to_dict()))
    t0 = time.perf_counter()
    trainer.fit(system, datamodule=datamodule)
    seconds = time.perf_counter() - t0
    checkpoint = Path(ckpt_cb.best_model_path or ckpt_cb.last_model_path or run_dir / "checkpoints" / "last.ckpt")
    if not checkpoint.exists():  # ModelCheckpoint saves at epoch ends; a max_steps stop mid-epoch still saves
        trainer.save_checkpoint(checkpoint)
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
