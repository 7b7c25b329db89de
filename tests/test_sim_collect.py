"""Collection: shards through the one writer that validate and train; Ctrl-C keeps finished episodes."""

import json

import numpy as np
import pytest

from panoptes.data.validate import validate_dataset
from panoptes.data.writer import read_manifest
from panoptes.robot import get_robot
from panoptes.sim import collect as collect_mod
from panoptes.sim.collect import CollectConfig, collect

SHORT = {"episode_seconds": 1.0}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("simdemo")
    cfg = CollectConfig(
        task="sweep-easy", episodes=2, out=str(root), width=32, height=32, task_overrides=SHORT, progress=False
    )
    summary = collect(cfg)
    assert summary.committed == 2 and not summary.interrupted
    return root


def test_shards_have_every_camera_at_10_hz_and_validate(dataset):
    robot = get_robot("robopanoptes")
    m = read_manifest(dataset)
    assert m["cameras"] == robot.camera_names and len(m["cameras"]) == 22  # 21 body + top-down
    assert m["obs_hz"] == 10.0 and m["control_hz"] == 30.0 and m["source"] == "sim" and m["task"] == "sweep-easy"
    assert m["n_episodes"] == 2 and [e["length"] for e in m["episodes"]] == [10, 10]
    assert m["episodes"][0]["info"]["seed"] == 0 and "expert_score" in m["episodes"][0]["info"]
    sidecar = json.loads((dataset / "ep000000.json").read_text())
    joints = np.array(sidecar["joints"])
    assert joints.shape == (10, 9) and np.abs(np.diff(joints, axis=0)).max() > 1e-3  # the expert moves
    report = validate_dataset(dataset, robot)
    assert report.ok, report.summary()
    assert report.image_shapes["head_tip"] == [(32, 32)]


def test_collected_shards_train_for_a_few_steps(dataset, tmp_path):
    from panoptes.config import experiment_from_dict
    from panoptes.training.fit import train

    cfg = experiment_from_dict({
        "name": "sim-smoke",
        "task": "sweep-easy",
        "output_dir": str(tmp_path / "runs"),
        "encoder": {"name": "tiny-cnn", "weights": "random"},
        "policy": {"n_layers": 1, "d_model": 32, "n_heads": 2, "d_ff": 64, "image_dim": 16, "dropout": 0.0},
        "data": {"path": str(dataset), "batch_size": 4, "num_workers": 0, "shuffle_buffer": 8},
        "optim": {"warmup_steps": 1},
        "train": {"max_steps": 3, "max_epochs": 1, "limit_val_batches": 0, "progress_bar": False, "accelerator": "cpu"},
        "tracking": {"enabled": False},
    })  # fmt: skip
    result = train(cfg)
    assert result.checkpoint.exists()

    # ... and the checkpoint drives the simulated robot through the evaluation path.
    from panoptes.sim.evaluate import EvalConfig, evaluate

    ecfg = EvalConfig(task="sweep-easy", episodes=1, width=32, height=32, task_overrides={"episode_seconds": 0.5},
                      out_dir=str(tmp_path / "eval"), sheets=False)  # fmt: skip
    out = evaluate(str(result.checkpoint), ecfg)
    assert out["variant"] == "sim-smoke" and out["episodes"][0]["stats"]["chunks"] == 1

    # The command works in a bare environment: loading the policy imports mujoco (through
    # pytorch-kinematics), so the CLI must pick the headless GL backend before that happens.
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    cmd = [sys.executable, "-m", "panoptes.cli.main", "sim", "eval", "--checkpoint", str(result.checkpoint),
           "--task", "sweep-easy", "--episodes", "1", "--size", "16", "--set", "episode_seconds=0.3",
           "--out", str(tmp_path / "eval2"), "--mlflow-uri", f"sqlite:///{tmp_path}/m.db"]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]


def test_interrupt_keeps_completed_episodes(tmp_path, monkeypatch):
    real = collect_mod.run_expert_episode
    calls = []

    def pressed_ctrl_c_in_the_second_episode(env, seed, record=None, episode_id="", *noise):
        calls.append(seed)
        if len(calls) == 2:
            record_steps = []

            def record_then_interrupt(step):
                record(step)
                record_steps.append(step)
                if len(record_steps) == 3:
                    raise KeyboardInterrupt

            return real(env, seed, record_then_interrupt, episode_id, *noise)
        return real(env, seed, record, episode_id, *noise)

    monkeypatch.setattr(collect_mod, "run_expert_episode", pressed_ctrl_c_in_the_second_episode)
    cfg = CollectConfig(
        task="sweep-easy", episodes=5, out=str(tmp_path), width=16, height=16, task_overrides=SHORT, progress=False
    )
    summary = collect(cfg)
    assert summary.interrupted and summary.committed == 1
    m = read_manifest(tmp_path)
    assert [e["id"] for e in m["episodes"]] == ["ep000000"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep000000.json", "ep000000.tar", "manifest.json"]


def test_cli_collect_eval_report(tmp_path, capsys):
    from panoptes.cli.main import main

    data, uri = tmp_path / "d", f"sqlite:///{tmp_path}/mlflow.db"
    short = ["--task", "sweep-easy", "--episodes", "1", "--size", "16", "--set", "episode_seconds=0.5"]
    assert main(["sim", "collect", *short, "--out", str(data), "--no-progress"]) == 0
    assert read_manifest(data)["n_episodes"] == 1
    assert "wrote 1 episode(s), 5 steps" in capsys.readouterr().out
    for ref in ("expert", "do-nothing"):
        args = ["sim", "eval", "--checkpoint", ref, *short, "--out", str(tmp_path / "eval"), "--mlflow-uri", uri]
        assert main([*args, "--no-sheets"]) == 0
    assert main(["report", "--mlflow-uri", uri, "--out", str(tmp_path / "report")]) == 0
    md = (tmp_path / "report" / "report.md").read_text()
    assert "expert (upper bound)" in md and "do-nothing (lower bound)" in md


def test_parallel_collection_writes_the_same_episodes(tmp_path):
    def sidecars(root):
        return [json.loads((root / f"ep00000{i}.json").read_text())["joints"] for i in range(2)]

    common = dict(
        task="sweep-easy", episodes=2, width=16, height=16, task_overrides={"episode_seconds": 0.5}, progress=False
    )
    a = collect(CollectConfig(out=str(tmp_path / "a"), **common))
    b = collect(CollectConfig(out=str(tmp_path / "b"), workers=2, **common))
    assert a.committed == b.committed == 2
    np.testing.assert_allclose(sidecars(tmp_path / "a"), sidecars(tmp_path / "b"))
    assert validate_dataset(tmp_path / "b").ok


def test_action_noise_perturbs_what_runs_but_records_the_expert_target():
    from panoptes.sim.collect import ActionNoise, run_expert_episode
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task

    env = SimRobot(get_task("sweep-easy", episode_seconds=1.5), SimConfig(cameras=()))
    clean, noisy = [], []
    run_expert_episode(env, 0, clean.append, "e")
    run_expert_episode(env, 0, noisy.append, "e", action_noise=0.05)
    assert len(clean) == len(noisy) == 15
    actions = lambda rs: np.array([r.action for r in rs])  # noqa: E731
    joints = lambda rs: np.array([r.joints for r in rs])  # noqa: E731
    np.testing.assert_allclose(actions(noisy), actions(clean), atol=1e-12)  # the label is the expert's
    assert np.abs(joints(noisy) - joints(clean)).max() > 0.01  # ... the states are off its path
    n = ActionNoise(9, 0.05, 0.4, 1 / 30, np.random.default_rng(0))
    samples = np.array([n.step() for _ in range(30_000)])
    assert abs(samples.std() - 0.05) < 0.005 and abs(samples.mean()) < 0.01
    lag = int(0.4 * 30)  # correlation e^-1 after one correlation time
    r = np.mean([np.corrcoef(samples[:-lag, j], samples[lag:, j])[0, 1] for j in range(9)])
    assert abs(r - np.exp(-1)) < 0.08
    with pytest.raises(ValueError, match="action_noise"):
        CollectConfig(action_noise=-0.1)
