"""Closed-loop evaluation: a short episode with a tiny policy writes its JSON, contact sheet and MLflow run."""

import json
from pathlib import Path

import numpy as np

from panoptes.sim.evaluate import EvalConfig, evaluate

SHORT = {"episode_seconds": 1.0}


class TinyPolicy:
    """Moves joint 0 a little each chunk and remembers what it saw."""

    camera_names = ["head_tip", "top_down"]
    T_o, T_p, T_a = 2, 16, 8

    def __init__(self) -> None:
        self.seen = []

    def predict_action(self, obs):
        self.seen.append({k: tuple(v.shape) for k, v in obs.items()})
        self.valid = obs["camera_valid"].numpy()
        q = obs["joints"][:, -1].numpy()
        a = np.repeat(q[:, None], self.T_p, axis=1)
        a[:, :, 0] += 0.1
        return a


def test_one_short_episode_writes_json_sheet_and_mlflow(tmp_path):
    policy = TinyPolicy()
    cfg = EvalConfig(task="sweep-easy", episodes=1, width=32, height=32, task_overrides=SHORT, out_dir=str(tmp_path),
                     mlflow_uri=f"sqlite:///{tmp_path}/mlflow.db", variant="tiny", sheet_size=48)  # fmt: skip
    result = evaluate(policy, cfg)
    data = json.loads(Path(result["json"]).read_text())
    assert data["task"] == "sweep-easy" and data["scenario"] == "nominal" and data["variant"] == "tiny"
    assert len(data["episodes"]) == 1 and 0.0 <= data["score_mean"] <= 1.0
    ep = data["episodes"][0]
    assert ep["stats"]["chunks"] == 2 and ep["stats"]["ticks"] == 30  # 1 s at 30 Hz, 8 of 16 actions per chunk
    assert Path(ep["sheet"]).stat().st_size > 1000
    assert policy.seen[0] == {"images": (1, 2, 2, 32, 32, 3), "camera_valid": (1, 2, 2), "joints": (1, 2, 9)}

    import mlflow

    runs = mlflow.MlflowClient(tracking_uri=cfg.mlflow_uri).search_runs(
        [mlflow.MlflowClient(tracking_uri=cfg.mlflow_uri).get_experiment_by_name(cfg.experiment).experiment_id]
    )
    assert len(runs) == 1 and runs[0].data.tags["variant"] == "tiny" and "score_mean" in runs[0].data.metrics


def test_dropout_scenario_reaches_the_policy_as_masks(tmp_path):
    policy = TinyPolicy()
    cfg = EvalConfig(task="sweep-easy", scenario="camera-dropout", episodes=1, width=16, height=16,
                     task_overrides={"episode_seconds": 4.0}, out_dir=str(tmp_path), sheets=False)  # fmt: skip
    result = evaluate(policy, cfg)
    stats = result["episodes"][0]["stats"]
    assert stats["camera_steps"] == 2 * 40 and stats["dropped"] == np.sum(result["episodes"][0]["stats"]["dropped"])
    assert result["blink_mode"] == "mask"


def test_reference_rows_run(tmp_path):
    for spec in ("expert", "do-nothing"):
        cfg = EvalConfig(task="sweep-easy", episodes=1, width=16, height=16, task_overrides=SHORT,
                         out_dir=str(tmp_path), sheets=False)  # fmt: skip
        result = evaluate(spec, cfg)
        assert result["variant"] == spec and len(result["episodes"]) == 1


def test_a_real_tiny_whole_body_policy_runs_closed_loop(tmp_path):
    import torch

    from panoptes.config import experiment_from_dict
    from panoptes.policy.model import WholeBodyPolicy
    from panoptes.robot import get_robot

    robot = get_robot("robopanoptes")
    cfg = experiment_from_dict({
        "name": "tiny", "encoder": {"name": "tiny-cnn", "weights": "random"},
        "policy": {"n_layers": 1, "d_model": 32, "n_heads": 2, "d_ff": 64, "image_dim": 16, "dropout": 0.0},
        "diffusion": {"inference_steps": 2},
    })  # fmt: skip
    J = robot.n_joints
    stats = {"joints": {"min": [-1.6] * J, "max": [1.6] * J}, "action": {"min": [-1.6] * J, "max": [1.6] * J},
             "pose": {"min": [-0.5, -0.5, -0.1] + [-1] * 6, "max": [0.5, 0.5, 0.6] + [1] * 6}}  # fmt: skip
    torch.manual_seed(0)
    policy = WholeBodyPolicy(cfg, robot, stats).eval()
    ecfg = EvalConfig(task="sweep-easy", episodes=1, width=32, height=32, task_overrides=SHORT, out_dir=str(tmp_path),
                      sheets=False, variant="tiny-wb")  # fmt: skip
    result = evaluate(policy, ecfg)
    assert result["episodes"][0]["stats"]["chunks"] == 2


def test_video_episodes_extremes_keeps_only_the_best_and_the_worst_video(tmp_path):
    """The others' frames are dropped undrawn; a video that stops being an extreme is removed."""
    from panoptes.sim.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(task="sweep-easy", episodes=4, width=32, height=32, task_overrides={"episode_seconds": 7.0},
                     out_dir=str(tmp_path), sheets=False, progress=False, video_episodes="extremes")  # fmt: skip
    result = evaluate("expert", cfg)
    scores = [e["score"] for e in result["episodes"]]
    assert len(set(scores)) > 1, scores  # the seeds must differ for the test to mean anything
    keep = {scores.index(max(scores)), scores.index(min(scores))}
    with_video = {k for k, e in enumerate(result["episodes"]) if e["video"]}
    assert with_video == keep, (scores, with_video)
    on_disk = sorted(p.name for p in tmp_path.rglob("*.mp4"))
    assert on_disk == sorted(Path(result["episodes"][k]["video"]).name for k in keep)
