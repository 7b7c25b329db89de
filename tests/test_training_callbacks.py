"""Closed-loop evaluation between epochs on a tiny real run, and the per-epoch line for logs."""

import io
import json

import pytest
import torch
from tests.test_training import dataset, tiny_cfg  # noqa: F401  (the module's synthetic-dataset fixture)

from panoptes.training.callbacks import BEST, EpochLine
from panoptes.training.checkpoint import load_policy


def test_closed_loop_eval_logs_scores_and_keeps_best_and_last(tmp_path, dataset, capsys):  # noqa: F811
    from mlflow.tracking import MlflowClient

    from panoptes.sim.backend import default_gl
    from panoptes.training.fit import train

    default_gl()
    cfg = tiny_cfg(tmp_path, dataset, "train.max_steps=-1", "train.max_epochs=2", "task=sweep-easy",
                   "closed_loop.enabled=true", "closed_loop.every_n_epochs=1", "closed_loop.episodes=1",
                   "closed_loop.size=32", "closed_loop.scenarios=[nominal,camera-dropout]",
                   "closed_loop.task_overrides={episode_seconds: 1.0}")  # fmt: skip
    result = train(cfg)
    ckpts = result.run_dir / "checkpoints"
    assert (ckpts / "last.ckpt").exists() and (ckpts / BEST).exists()
    assert sorted(p.name for p in ckpts.iterdir()) == [BEST, "last.ckpt", "resume.ckpt"]  # the candidates are removed
    loaded = load_policy(ckpts / BEST)  # a real panoptes checkpoint
    assert loaded.cfg.name == cfg.name
    report = json.loads((result.run_dir / "closed_loop.json").read_text())
    assert [h["epoch"] for h in report["history"]] == [1, 2]
    for h in report["history"]:
        assert set(h["scores"]) == {"nominal", "camera-dropout"} and h["seconds"] > 0
    assert report["best_score"] == max(h["score"] for h in report["history"])
    client = MlflowClient(tracking_uri=cfg.tracking.uri)
    for key in ("eval/score/nominal", "eval/score/camera-dropout", "eval/score"):
        history = client.get_metric_history(result.mlflow_run_id, key)
        assert len(history) == 2 and all(0.0 <= m.value <= 1.0 for m in history)
    assert "train/loss_epoch" in client.get_run(result.mlflow_run_id).data.metrics  # next to the losses
    err = capsys.readouterr().err
    assert err.count("closed-loop eval at epoch") == 2
    assert "epoch 2/2" in err and "steps/s" in err and "left" in err and "closed-loop" in err


def test_closed_loop_every_n_steps_evaluates_by_step_and_a_resumed_run_keeps_its_history(tmp_path, dataset):  # noqa: F811
    from panoptes.sim.backend import default_gl
    from panoptes.training.fit import train

    default_gl()
    cfg = tiny_cfg(tmp_path, dataset, "train.max_steps=4", "train.max_epochs=100", "task=sweep-easy",
                   "closed_loop.enabled=true", "closed_loop.every_n_steps=2", "closed_loop.episodes=2",
                   "closed_loop.size=32", "closed_loop.task_overrides={episode_seconds: 0.5}")  # fmt: skip
    result = train(cfg)
    history = json.loads((result.run_dir / "closed_loop.json").read_text())["history"]
    assert [h["step"] for h in history] == [2, 4]
    assert [e["seed"] for e in history[0]["episodes"]["nominal"]] == [200_000, 200_001]  # its own seeds
    # A callback built on the same folder (a resumed run) starts from that history, not from nothing.
    from panoptes.sim.closed_loop import ClosedLoopEval

    again = ClosedLoopEval(cfg.closed_loop, result.run_dir, cfg.task)
    assert [h["step"] for h in again.history] == [2, 4] and again.best_score == max(h["score"] for h in history)


def test_closed_loop_is_off_in_the_paper_config():
    from pathlib import Path

    from panoptes.config import load_experiment

    cfg = load_experiment(Path(__file__).resolve().parents[1] / "experiments" / "sweep" / "whole_body.yaml")
    assert cfg.closed_loop.enabled is False
    with pytest.raises(ValueError, match="every_n_epochs"):
        load_experiment(Path(__file__).resolve().parents[1] / "experiments" / "sweep" / "whole_body.yaml",
                        ["closed_loop.every_n_epochs=0"])  # fmt: skip


def test_epoch_line_reports_loss_rate_and_time_left():
    class Trainer:
        is_global_zero = True
        current_epoch = 1
        max_epochs = 4
        max_steps = -1
        global_step = 20
        callback_metrics = {"train/loss_epoch": torch.tensor(0.5), "val/loss": torch.tensor(0.25)}

    out = io.StringIO()
    line = EpochLine(out)
    line.on_train_start(Trainer, None)
    Trainer.global_step = 10
    line.on_train_epoch_start(Trainer, None)
    Trainer.global_step = 20
    line.on_train_batch_end(Trainer, None, None, None, 9)
    line.on_train_epoch_end(Trainer, None)
    text = out.getvalue()
    assert text.startswith("epoch 2/4  step 20  loss 0.5000  val loss 0.2500") and "steps/s" in text
    assert text.rstrip().endswith("left") and text.count("\n") == 1
