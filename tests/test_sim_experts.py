"""Scripted experts: whole-body motion, privileged state, recovery; their own success on 10 seeds."""

import numpy as np
import pytest

from panoptes.sim.collect import run_expert_episode
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.experts.flat import flat_pose
from panoptes.sim.tasks import get_task


def test_flat_pose_lays_the_body_on_the_table_at_the_heading():
    from panoptes.sim.backend import import_mujoco

    mj = import_mujoco()
    env = SimRobot(get_task("sweep-easy"), SimConfig(cameras=()))
    for side, heading in ((1, 0.4), (1, 2.5), (-1, 4.0), (-1, 5.8)):
        env.data.qpos[:9] = flat_pose(side, heading)
        mj.mj_kinematics(env.model, env.data)
        p = np.array([env.data.xpos[mj.mj_name2id(env.model, mj.mjtObj.mjOBJ_BODY, f"link{k}")] for k in range(2, 10)])
        d = p[-1] - p[0]
        assert np.arctan2(d[1], d[0]) % (2 * np.pi) == pytest.approx(heading, abs=0.02)
        assert np.all(np.abs(p[:, 2] - 0.0305) < 0.005)


def test_sweep_expert_uses_the_body_and_moves_blocks_in():
    env = SimRobot(get_task("sweep-easy", episode_seconds=12.0), SimConfig(cameras=()))
    score, _ = run_expert_episode(env, seed=0)
    assert score > 0.3  # the first half-turn and scoop alone bring several blocks in


# Floors a little under what we measured (see src/panoptes/sim/README.md), so a regression fails.
EXPECTED = {"sweep": 0.6, "sweep-easy": 0.9, "sweep-large": 0.3, "sweep-mixed": 0.45, "unbox": 0.9, "stow": 0.6}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(EXPECTED))
def test_expert_success_on_10_seeds(name):
    env = SimRobot(get_task(name), SimConfig(cameras=()))
    scores = [run_expert_episode(env, seed=s)[0] for s in range(10)]
    print(f"\nexpert {name}: mean score {np.mean(scores):.3f} over 10 seeds: {np.round(scores, 2).tolist()}")
    assert np.mean(scores) >= EXPECTED[name]


# ---- the expert registry: experts depend on tasks, never the reverse ------------------------------------


def test_tasks_do_not_import_experts():
    import ast
    import subprocess
    import sys
    from pathlib import Path

    import panoptes.sim.tasks as task_pkg

    for path in Path(task_pkg.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(n.startswith("panoptes.sim.experts") for n in names), f"{path.name} imports an expert"
    code = (
        "import sys; from panoptes.sim.tasks import get_task; get_task('sweep'); "
        "assert not [m for m in sys.modules if m.startswith('panoptes.sim.experts')], 'tasks imported experts'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_every_registered_task_has_an_expert():
    from panoptes import catalogue
    from panoptes.sim.experts import ScriptedExpert, make_expert

    for name in catalogue.tasks.names():
        task = get_task(name)
        expert = make_expert(task, np.random.default_rng(0))
        assert isinstance(expert, ScriptedExpert) and expert.task is task


PLUGIN_MODULE = '''
import numpy as np
from panoptes.sim.experts.base import ScriptedExpert, Segment
from panoptes.sim.tasks.base import SimTask, TaskEntry, TaskOptions, TaskScore

GOAL = 0.6


class TurnTask(SimTask):
    """Turn the base joint to GOAL; nothing in the scene."""

    name = "turn"
    paper_row = "none (a plugin's toy task)"

    def build(self, scene):
        pass

    def reset(self, model, data, rng):
        pass

    def score(self, model, data):
        ok = abs(float(data.qpos[0]) - GOAL) < 0.05
        return TaskScore(score=float(ok), success=ok)


class TurnExpert(ScriptedExpert):
    def script(self, model, data):
        goal = np.array(data.qpos[:9], dtype=float)
        goal[0] = GOAL
        yield Segment(goal, 0.8, "turn")


ENTRY = TaskEntry(name="turn", task_class=TurnTask, options=TaskOptions(episode_seconds=1.5), description="toy")
'''


def test_a_plugin_task_brings_its_own_expert_through_entry_points(tmp_path, monkeypatch):
    import sys

    from panoptes import catalogue
    from panoptes.sim.experts import make_expert

    # A real distribution on sys.path (module + dist-info with entry points), found by importlib.metadata.
    (tmp_path / "panoptes_turn_plugin.py").write_text(PLUGIN_MODULE)
    info = tmp_path / "panoptes_turn_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: panoptes-turn-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[panoptes.tasks]\nturn = panoptes_turn_plugin:ENTRY\n\n[panoptes.experts]\nturn = panoptes_turn_plugin:TurnExpert\n"
    )
    for reg in (catalogue.tasks, catalogue.experts):
        reg.names()  # built-ins in place before the registry is swapped for a copy
        monkeypatch.setattr(reg, "_entries", dict(reg._entries))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "panoptes_turn_plugin", raising=False)
    for reg in (catalogue.tasks, catalogue.experts):
        reg.reload_plugins()
    assert "turn" in catalogue.tasks.names() and "turn" in catalogue.experts.names()

    env = SimRobot(get_task("turn"), SimConfig(cameras=()))
    score, _ = run_expert_episode(env, seed=0)
    assert score == 1.0 and type(make_expert(env.task, np.random.default_rng(0))).__name__ == "TurnExpert"
    sys.modules.pop("panoptes_turn_plugin", None)


def test_a_task_without_an_expert_says_how_to_register_one():
    from panoptes.sim.experts import make_expert
    from panoptes.sim.tasks.base import SimTask

    class Lonely(SimTask):
        name = "lonely"
        paper_row = "none"

        def build(self, scene): ...
        def reset(self, model, data, rng): ...
        def score(self, model, data): ...

    with pytest.raises(LookupError, match=r"no scripted expert .* 'lonely'.*sweep.*panoptes\.experts"):
        make_expert(Lonely(), np.random.default_rng(0))
