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
