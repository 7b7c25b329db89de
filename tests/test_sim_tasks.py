"""Tasks: registered without MuJoCo, seeded initial states, and the paper's metrics."""

import subprocess
import sys

import numpy as np
import pytest

from panoptes.catalogue import tasks
from panoptes.sim.backend import import_mujoco
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.tasks import get_task
from panoptes.sim.tasks.base import TRAIN_COLOURS, UNSEEN_COLOURS, free_body_qpos_address
from panoptes.sim.tasks.stow import TRAY_LENGTH

mj = import_mujoco()


def test_tasks_register_without_importing_mujoco():
    code = (
        "import sys; from panoptes import catalogue; names = catalogue.tasks.names(); "
        "assert {'sweep', 'unbox', 'stow'} <= set(names), names; "
        "assert 'mujoco' not in sys.modules, 'mujoco imported at registration'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(KeyError, match="sweep"):
        tasks.get("sweeep")


def make(name, **kw):
    env = SimRobot(get_task(name, **kw), SimConfig(cameras=()))
    return env


def positions(env):
    return env.data.qpos.copy()


def test_initial_states_are_seeded():
    env = make("sweep")
    env.reset(5)
    a = positions(env)
    env.reset(5)
    assert np.array_equal(a, positions(env))
    env.reset(6)
    assert not np.allclose(a, positions(env))


def test_sweep_score_counts_objects_in_the_zone():
    env = make("sweep")
    env.reset(1)
    assert env.score().score == 0.0  # everything starts in the ring
    task = env.task
    for i, name in enumerate(task.objects[:12]):
        a = free_body_qpos_address(env.model, name)
        env.data.qpos[a : a + 3] = (0.06 if i % 2 else -0.06, -0.08 + 0.014 * i, 0.016)
    mj.mj_forward(env.model, env.data)
    s = env.score()
    assert s.score == pytest.approx(0.5) and not s.success and s.info["in_zone"] == 12


def test_a_large_object_must_be_upright_in_the_zone():
    env = make("sweep-large")
    env.reset(0)
    a = free_body_qpos_address(env.model, "large0")
    env.data.qpos[a : a + 3] = (0.07, 0.0, 0.05)
    mj.mj_forward(env.model, env.data)
    assert env.score().score == 1.0
    env.data.qpos[a + 3 : a + 7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0)  # on its side
    mj.mj_forward(env.model, env.data)
    assert env.score().score == 0.0


def test_sweep_places_blocks_under_the_shelf():
    env = make("sweep")
    env.reset(2)
    sid = mj.mj_name2id(env.model, mj.mjtObj.mjOBJ_GEOM, "shelf_board")
    under = 0
    for name in env.task.objects:
        bid = mj.mj_name2id(env.model, mj.mjtObj.mjOBJ_BODY, name)
        local = env.data.geom_xmat[sid].reshape(3, 3).T @ (env.data.xpos[bid] - env.data.geom_xpos[sid])
        under += bool(np.all(np.abs(local[:2]) < env.model.geom_size[sid][:2]) and local[2] < 0)
    assert under == env.task.options.n_under_shelf


def test_unbox_success_is_the_lid_off_the_box():
    env = make("unbox")
    env.reset(0)
    assert env.score().score == 0.0
    a = free_body_qpos_address(env.model, "lid")
    env.data.qpos[a : a + 2] += 0.1
    mj.mj_forward(env.model, env.data)
    assert env.score().success


def test_stow_success_needs_both_inside_and_the_drawer_closed():
    env = make("stow")
    env.reset(0)
    task = env.task
    assert not env.score().success and task.drawer_opening(env.data) > 0.1
    for i in range(2):  # onto the open drawer's floor
        a = free_body_qpos_address(env.model, f"item{i}")
        env.data.qpos[a : a + 2] = task.to_world(np.array([-0.1 + 0.04 * i, 0.0]))
    mj.mj_forward(env.model, env.data)
    assert task.items_inside(env.data).all() and not env.score().success  # still open
    slide = mj.mj_name2id(env.model, mj.mjtObj.mjOBJ_JOINT, "drawer_slide")
    env.data.qpos[env.model.jnt_qposadr[slide]] = 0.0  # closed; the items did not ride along here
    mj.mj_forward(env.model, env.data)
    assert not env.score().success
    for i in range(2):
        a = free_body_qpos_address(env.model, f"item{i}")
        env.data.qpos[a : a + 2] = task.to_world(np.array([0.03 + 0.05 * i, 0.0]))
    mj.mj_forward(env.model, env.data)
    assert env.score().success and TRAY_LENGTH > 0.1


@pytest.mark.parametrize("name", ["sweep", "unbox", "stow"])
def test_unseen_colours_and_shapes(name):
    def uses(env, colours):
        d = np.abs(env.model.geom_rgba[:, None, :3] - np.asarray(colours)[None]).max(-1)
        return bool((d < 1e-6).any())

    for palette, colours, other in (
        ("train", TRAIN_COLOURS, UNSEEN_COLOURS),
        ("unseen", UNSEEN_COLOURS, TRAIN_COLOURS),
    ):
        env = make(name, palette=palette)
        env.reset(0)
        assert uses(env, colours) and not uses(env, other)
    train = make(name)
    unseen = make(name, shapes="unseen")
    assert sorted(train.model.geom_type) != sorted(unseen.model.geom_type)
