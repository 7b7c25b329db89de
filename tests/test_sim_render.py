"""Headless rendering: every camera in one pass, any size, shadows off, appearance changes."""

import numpy as np
import pytest

from panoptes.catalogue import tasks
from panoptes.interfaces import FrameSource, JointSink, JointSource
from panoptes.sim.backend import import_mujoco
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.mjcf import AppearanceKind, RobotAppearance

mj = import_mujoco()


@pytest.fixture(scope="module")
def env():
    e = SimRobot(tasks.get("sweep-easy").make(), SimConfig(width=40, height=32))
    e.reset(0)
    yield e
    e.close()


def test_renders_all_22_cameras_at_the_set_size(env):
    assert isinstance(env, FrameSource) and isinstance(env, JointSource) and isinstance(env, JointSink)
    frames = env.latest_frames()
    assert [f.camera for f in frames] == env.robot.camera_names and len(frames) == 22
    for f in frames:
        assert f.image.shape == (32, 40, 3) and f.image.dtype == np.uint8 and f.timestamp == 0.0
    stack = np.stack([f.image for f in frames])
    assert stack.std() > 5  # not blank
    assert len({f.image.tobytes() for f in frames}) > 15  # the cameras see different things


def test_one_pass_matches_mujocos_own_renderer(env):
    images = env.render()
    for name in ("head_tip", "link5_side0", "top_down"):
        r = mj.Renderer(env.model, 32, 40)
        r.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = False
        r.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = False
        r.update_scene(env.data, camera=name)
        expected = r.render()
        r.close()
        assert np.array_equal(expected, images[env.robot.camera_names.index(name)])


def test_shadows_are_off_by_default(env):
    assert env.model.vis.quality.shadowsize == 0
    assert all(not env.model.light_castshadow[i] for i in range(env.model.nlight))


def test_frames_are_cached_per_physics_time(env):
    a = env.latest_frames()
    b = env.latest_frames()
    assert a[0].seq == b[0].seq
    env.step_control()
    assert env.latest_frames()[0].seq == a[0].seq + 1


@pytest.mark.parametrize("kind", [AppearanceKind.STICKERS, AppearanceKind.CHECKER])
def test_robot_appearance_changes_what_cameras_see(kind):
    def view(appearance):
        e = SimRobot(
            tasks.get("sweep-easy").make(), SimConfig(width=32, height=32, cameras=("top_down",), appearance=appearance)
        )
        e.reset(0)
        q = np.zeros(9)
        q[0] = -1.2  # lean the body over so the top-down camera sees its side
        e.data.qpos[:9] = q
        mj.mj_forward(e.model, e.data)
        img = e.render()[0]
        e.close()
        return img

    plain = view(RobotAppearance())
    changed = view(RobotAppearance(kind=kind))
    assert np.abs(plain.astype(int) - changed.astype(int)).sum() > 100
