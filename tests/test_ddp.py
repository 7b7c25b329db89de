"""Multi-process training: Lightning DDP over 2 CPU processes (gloo), the shards split by rank and by
DataLoader worker. In one epoch every training window is seen exactly once across the ranks, and
every rank takes the same number of steps.

The two processes are started the way ``torchrun`` or a cluster scheduler starts them (the same
script, with MASTER_ADDR / MASTER_PORT / WORLD_SIZE / NODE_RANK / LOCAL_RANK in the environment), so
Lightning's ``strategy="ddp"`` joins them instead of launching its own. This file is also that
script: ``python tests/test_ddp.py <dataset> <out.json>``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

CAMERAS = ["head_front", "head_back", "head_left", "head_right"]  # the "neck" variant
LENGTHS = [20, 17, 23, 14, 19]  # 12, 9, 15, 6, 11 windows with T_p=16, pad_after=7: 53 windows, odd on purpose
OVERRIDES = [
    "encoder.name=tiny-cnn",
    "encoder.weights=random",
    "observation.variant=neck",
    "policy.n_layers=1",
    "policy.d_model=32",
    "policy.n_heads=2",
    "policy.d_ff=64",
    "policy.image_dim=16",
    "data.batch_size=4",
    "data.num_workers=2",
    "train.max_epochs=1",
    "train.progress_bar=false",
    "optim.warmup_steps=1",
    "tracking.enabled=false",
]


def worker(dataset: str, out: str) -> None:
    """One DDP rank: train one epoch and write the (episode id, t) of every window it trained on."""
    import lightning.pytorch as pl
    import torch
    from lightning.pytorch.callbacks import Callback

    from panoptes.config import load_experiment
    from panoptes.data.datamodule import DemoDataModule
    from panoptes.robot import get_robot
    from panoptes.training.ema import PowerEMA
    from panoptes.training.system import PolicySystem

    torch.set_num_threads(1)
    experiments = Path(__file__).resolve().parents[1] / "experiments"
    cfg = load_experiment(experiments / "sweep" / "whole_body.yaml", [*OVERRIDES, f"data.path={dataset}"])
    pl.seed_everything(0, verbose=False)
    robot = get_robot(cfg.robot)
    system = PolicySystem(cfg, robot)
    datamodule = DemoDataModule(cfg, robot, encoder=system.policy.encoder)
    datamodule.setup("fit")
    system.set_stats(datamodule.stats)
    seen: list[list] = []

    class Record(Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            ids = datamodule.episode_ids("train")
            seen.extend([ids[e], t] for e, t in zip(batch["episode"].tolist(), batch["t"].tolist()))

    trainer = pl.Trainer(
        accelerator="cpu",
        devices=2,
        num_nodes=1,
        strategy="ddp",
        max_epochs=1,
        limit_val_batches=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[Record(), PowerEMA(power=cfg.ema.power, max_decay=cfg.ema.max_decay)],
    )
    trainer.fit(system, datamodule=datamodule)
    group = torch.distributed.group.WORLD
    info = {
        "rank": trainer.global_rank,
        "world_size": trainer.world_size,
        "backend": torch.distributed.get_backend(group),
        "steps": trainer.global_step,
        "windows": seen,
    }
    Path(out).write_text(json.dumps(info))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_ranks_see_every_window_exactly_once(tmp_path):
    from panoptes.data.plan import WindowSpec
    from panoptes.data.synthetic import write_synthetic_dataset
    from panoptes.robot import get_robot

    robot = get_robot("robopanoptes")
    data = tmp_path / "data"
    write_synthetic_dataset(data, robot, len(LENGTHS), LENGTHS, 32, cameras=CAMERAS, seed=1, val_every=100)
    port = _free_port()
    procs, outs = [], []
    for rank in range(2):
        out = tmp_path / f"rank{rank}.json"
        env = {
            **os.environ,
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "WORLD_SIZE": "2",
            "NODE_RANK": "0",
            "LOCAL_RANK": str(rank),
            "RANK": str(rank),
            "OMP_NUM_THREADS": "1",
            "PYTHONWARNINGS": "ignore",
        }
        cmd = [sys.executable, __file__, str(data), str(out)]
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        outs.append(out)
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=120)[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("the DDP ranks did not finish in 120 s")
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]
    ranks = [json.loads(o.read_text()) for o in outs]

    assert sorted(r["rank"] for r in ranks) == [0, 1]
    assert all(r["world_size"] == 2 and r["backend"] == "gloo" for r in ranks)
    spec = WindowSpec(T_o=2, T_p=16, pad_after=7)  # the paper's T_o, T_p; pad_after = T_a - 1
    ids = [f"{e['id']}" for e in json.loads((data / "manifest.json").read_text())["episodes"]]
    expected = sorted((i, t) for i, n in zip(ids, LENGTHS) for t in range(spec.n_windows(n)))
    seen = sorted(tuple(w) for r in ranks for w in r["windows"])
    assert seen == expected  # every window once: none missing, none twice
    assert not set(map(tuple, ranks[0]["windows"])) & set(map(tuple, ranks[1]["windows"]))
    assert ranks[0]["steps"] == ranks[1]["steps"] > 0  # the same step count, so DDP never waits on a rank


if __name__ == "__main__":
    worker(sys.argv[1], sys.argv[2])


def test_one_run_folder_for_all_ranks(tmp_path, monkeypatch):
    """Rank 0 makes the run folder and exports it; the ranks it launches reuse it and write nothing."""
    from panoptes.config import load_experiment
    from panoptes.training.fit import RUN_DIR_ENV, resolve_run_dir

    experiments = Path(__file__).resolve().parents[1] / "experiments"
    cfg = load_experiment(experiments / "sweep" / "whole_body.yaml", [f"output_dir={tmp_path}"])
    for var in ("RANK", "NODE_RANK", "LOCAL_RANK", RUN_DIR_ENV):
        monkeypatch.delenv(var, raising=False)
    run_dir, owner = resolve_run_dir(cfg)
    assert owner and run_dir.is_dir() and os.environ[RUN_DIR_ENV] == str(run_dir.resolve())
    monkeypatch.setenv("LOCAL_RANK", "1")  # what Lightning's launcher gives the second process
    assert resolve_run_dir(cfg) == (run_dir.resolve(), False)
    monkeypatch.delenv(RUN_DIR_ENV)
    other, owner = resolve_run_dir(cfg)  # a rank started without the folder: it makes none
    assert not owner and not other.exists()
    assert sorted(p.name for p in (tmp_path / cfg.name).iterdir()) == [run_dir.name]
    # a run being continued is named by the caller, whatever the environment says, and exported for
    # the ranks this process launches
    monkeypatch.delenv("LOCAL_RANK")
    monkeypatch.setenv(RUN_DIR_ENV, str(tmp_path / "elsewhere"))
    resumed = tmp_path / cfg.name / ".." / cfg.name / run_dir.name
    assert resolve_run_dir(cfg, resumed) == (run_dir.resolve(), True)
    assert os.environ[RUN_DIR_ENV] == str(run_dir.resolve()) and not (tmp_path / "elsewhere").exists()
