"""Robot layouts as data: RoboPanoptes is a YAML file, and a second layout (5 joints, 11 body cameras)
runs end to end at toy size with no code change: sim collect, train, sim eval."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from panoptes import catalogue
from panoptes.robot import get_robot
from panoptes.robot.layout import LAYOUTS, description_from_dict, load_description, register_layout

SNAKE5 = Path(__file__).resolve().parent / "layouts" / "snake5.yaml"
# RoboPanoptes' id when its description was Python code (robot/robopanoptes.py before the layout file):
# the file states exactly the same geometry, so every dataset and checkpoint recorded before still loads.
ROBOPANOPTES_ID = "robopanoptes-9288c36747ed"


def test_robopanoptes_is_a_layout_file_with_the_same_geometry():
    robot = get_robot("robopanoptes")
    assert robot.description_id == ROBOPANOPTES_ID
    assert robot.n_joints == 9 and len(robot.body_cameras) == 21 and robot.camera_names[-1] == "top_down"
    assert load_description(LAYOUTS / "robopanoptes.yaml") == robot


def test_a_layout_loads_by_path_or_registers_by_name(monkeypatch):
    snake = get_robot(str(SNAKE5))
    assert snake.name == "snake5" and snake.n_joints == 5 and len(snake.body_cameras) == 11
    assert snake.camera("head_tip").link == 5
    catalogue.robots.names()
    monkeypatch.setattr(catalogue.robots, "_entries", dict(catalogue.robots._entries))
    register_layout("snake5", SNAKE5)
    assert get_robot("snake5") == snake and "snake5" in catalogue.robots.names()


def test_layout_mistakes_are_named(tmp_path):
    data = yaml.safe_load(SNAKE5.read_text())
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['colour'\] in x.yaml: cameras\[0\]; valid keys"):
        description_from_dict({**data, "cameras": [{**data["cameras"][0], "colour": "red"}]}, "x.yaml")
    with pytest.raises(ValueError, match=r"names rotation 'sideways'; defined: \['back'"):
        description_from_dict({**data, "cameras": [{**data["cameras"][0], "rotation": "sideways"}]}, "x.yaml")
    with pytest.raises(ValueError, match="rides on link 7; links are 0..5"):
        description_from_dict({**data, "cameras": [{**data["cameras"][0], "link": 7}]}, "x.yaml")
    with pytest.raises(FileNotFoundError, match="robot layout .*nowhere.yaml does not exist.*robopanoptes"):
        get_robot(str(tmp_path / "nowhere.yaml"))


TURN = '''
import numpy as np
from panoptes.sim.experts.base import ScriptedExpert, Segment
from panoptes.sim.tasks.base import SimTask, TaskEntry, TaskOptions, TaskScore


class TurnTask(SimTask):
    """Turn the base joint to 0.6 rad, whatever the robot; nothing in the scene."""

    name = "turn"
    paper_row = "none (a toy task for layouts)"

    def build(self, scene):
        pass

    def reset(self, model, data, rng):
        pass

    def score(self, model, data):
        ok = abs(float(data.qpos[0]) - 0.6) < 0.1
        return TaskScore(score=float(ok), success=ok)


class TurnExpert(ScriptedExpert):
    def script(self, model, data):
        goal = np.zeros(model.nu)
        goal[0] = 0.6
        yield Segment(goal, 0.6, "turn")
'''


@pytest.fixture
def turn_task(tmp_path, monkeypatch):
    """A toy task and its expert, registered the way a plugin would (no library code knows them)."""
    import sys

    from panoptes.sim.tasks.base import TaskEntry, TaskOptions

    (tmp_path / "panoptes_turn_layout.py").write_text(TURN)
    monkeypatch.syspath_prepend(str(tmp_path))
    import panoptes_turn_layout as turn

    for reg in (catalogue.tasks, catalogue.experts):
        reg.names()
        monkeypatch.setattr(reg, "_entries", dict(reg._entries))
    entry = TaskEntry(name="turn", task_class=turn.TurnTask, options=TaskOptions(episode_seconds=1.2), description="")
    catalogue.tasks.add("turn", entry)
    catalogue.experts.add("turn", turn.TurnExpert)
    yield
    sys.modules.pop("panoptes_turn_layout", None)


def test_a_second_layout_collects_trains_and_evaluates_with_no_code_change(tmp_path, turn_task):
    from panoptes.config import load_experiment
    from panoptes.sim.collect import CollectConfig, collect
    from panoptes.sim.evaluate import EvalConfig, evaluate
    from panoptes.training.checkpoint import load_policy
    from panoptes.training.fit import train

    snake = get_robot(str(SNAKE5))
    data = tmp_path / "data"
    summary = collect(
        CollectConfig(task="turn", robot=str(SNAKE5), episodes=3, out=str(data), width=16, height=16, progress=False)
    )
    assert summary.committed == 3 and np.mean(summary.scores) == 1.0  # the expert solves the toy task
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["description_id"] == snake.description_id

    experiments = Path(__file__).resolve().parents[1] / "experiments"
    cfg = load_experiment(
        experiments / "sweep" / "whole_body.yaml",
        [
            f"robot={SNAKE5}",
            "task=turn",
            "observation.variant=whole-body",  # every body camera of this layout: 11
            "encoder.name=tiny-cnn",
            "encoder.weights=random",
            "policy.n_layers=1",
            "policy.d_model=32",
            "policy.n_heads=2",
            "policy.d_ff=64",
            "policy.image_dim=16",
            "diffusion.inference_steps=2",
            "data.batch_size=4",
            "data.num_workers=0",
            "train.max_steps=2",
            "train.progress_bar=false",
            "tracking.enabled=false",
            f"data.path={data}",
            f"output_dir={tmp_path / 'runs'}",
        ],
    )
    result = train(cfg)
    loaded = load_policy(result.checkpoint)  # the robot comes back from its layout file
    assert loaded.robot == snake and loaded.policy.n_joints == 5
    assert loaded.policy.camera_names == [c.name for c in snake.body_cameras] and loaded.policy.n_cond_tokens == 25

    out = evaluate(
        str(result.checkpoint),
        EvalConfig(task="turn", episodes=1, width=16, height=16, sheets=False, out_dir=str(tmp_path / "eval")),
    )
    assert len(out["episodes"]) == 1 and 0.0 <= out["score_mean"] <= 1.0
    assert out["episodes"][0]["stats"]["chunks"] >= 1  # the policy drove the 5-joint robot
