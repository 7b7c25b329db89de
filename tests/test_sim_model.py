"""The MuJoCo model is generated from the robot description and agrees with its kinematics."""

import dataclasses
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from panoptes.catalogue import tasks
from panoptes.robot import get_robot
from panoptes.robot.description import Joint
from panoptes.robot.kinematics import CameraKinematics
from panoptes.sim.backend import import_mujoco
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.mjcf import ActuatorParams, rotation_to_quat
from panoptes.sim.scene import SceneBuilder, mujoco_warnings

mj = import_mujoco()


def camera_errors(desc, model, data, q):
    data.qpos[: desc.n_joints] = q
    mj.mj_forward(model, data)
    fk = CameraKinematics(desc).matrices(torch.tensor(q, dtype=torch.float64)).numpy()
    pos = rot = 0.0
    for i, cam in enumerate(desc.cameras):
        cid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, cam.name)
        pos = max(pos, np.abs(data.cam_xpos[cid] - fk[i, :3, 3]).max())
        rot = max(rot, np.abs(data.cam_xmat[cid].reshape(3, 3) - fk[i, :3, :3]).max())
    return pos, rot


def test_camera_poses_equal_forward_kinematics():
    desc = get_robot("robopanoptes")
    model = SceneBuilder(robot=desc).compile()
    data = mj.MjData(model)
    rng = np.random.default_rng(0)
    for q in [np.zeros(desc.n_joints), *rng.uniform(-1.57, 1.57, (5, desc.n_joints))]:
        pos, rot = camera_errors(desc, model, data, q)
        assert pos < 1e-5 and rot < 1e-5


def test_model_follows_a_changed_description():
    """No geometry is restated in the simulator: stretch the links and the model stretches with them."""
    desc = get_robot("robopanoptes")
    joints = tuple(dataclasses.replace(j, anchor=(0, 0, j.anchor[2] * 1.1)) for j in desc.joints)
    desc2 = dataclasses.replace(desc, joints=joints)
    model = SceneBuilder(robot=desc2).compile()
    pos, rot = camera_errors(desc2, model, mj.MjData(model), np.full(desc.n_joints, 0.3))
    assert pos < 1e-5 and rot < 1e-5


def test_links_actuators_cameras_and_joints():
    desc = get_robot("robopanoptes")
    b = SceneBuilder(robot=desc)
    model = b.compile()
    root = ET.fromstring(b.to_xml())
    p = ActuatorParams()
    for k in range(1, desc.n_joints + 1):
        gid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, f"link{k}_shell")
        assert gid >= 0 and model.geom_contype[gid] and model.geom_type[gid] == mj.mjtGeom.mjGEOM_BOX
    for j in desc.joints:
        jid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_JOINT, j.name)
        np.testing.assert_allclose(model.jnt_range[jid], [-np.pi / 2, np.pi / 2])
        dof = model.jnt_dofadr[jid]
        assert model.dof_damping[dof] == pytest.approx(1.084) and model.dof_armature[dof] == pytest.approx(0.045)
        assert model.dof_frictionloss[dof] == pytest.approx(0.03)
    for a in root.iter("position"):
        assert float(a.get("kp")) == pytest.approx(21.1)
        assert a.get("forcerange") == f"{-p.torque_limit:.9g} {p.torque_limit:.9g}"
    for cam in desc.cameras:
        cid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, cam.name)
        assert model.cam_fovy[cid] == pytest.approx(50.0)
    top = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, "top_down")
    assert model.cam_bodyid[top] == 0  # mounted in the world


def test_every_camera_sits_outside_its_shell():
    desc = get_robot("robopanoptes")
    model = SceneBuilder(robot=desc).compile()
    data = mj.MjData(model)
    mj.mj_forward(model, data)
    for cam in desc.body_cameras:
        cid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, cam.name)
        gid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, f"link{cam.link}_shell")
        local = data.geom_xmat[gid].reshape(3, 3).T @ (data.cam_xpos[cid] - data.geom_xpos[gid])
        assert np.any(np.abs(local) > model.geom_size[gid] + 1e-4), cam.name


def test_quaternions_reproduce_rotations():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = np.zeros(9)
        mj.mju_quat2Mat(R, q)
        q2 = rotation_to_quat(R.reshape(3, 3))
        assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9


@pytest.mark.parametrize("name", tasks.names())
def test_every_scene_compiles_and_steps_a_second_without_warnings(name):
    entry = tasks.get(name)
    env = SimRobot(entry.make(), SimConfig(cameras=()))
    env.reset(seed=3)
    env.command_joints(np.full(env.robot.n_joints, 0.2))
    for _ in range(30):
        env.step_control()
    assert env.data.time == pytest.approx(1.0, abs=1e-6)
    assert mujoco_warnings(env.data) == {}
    assert np.isfinite(env.data.qpos).all()


def test_joint_targets_are_clamped_to_the_range():
    env = SimRobot(tasks.get("sweep-easy").make(), SimConfig(cameras=()))
    env.reset(0)
    env.command_joints(np.full(9, 3.0))
    assert np.all(env.target == pytest.approx(np.pi / 2))
    with pytest.raises(ValueError):
        env.command_joints(np.zeros(3))


def test_bad_joint_description_is_refused():
    with pytest.raises(ValueError):
        Joint(name="j", anchor=(0, 0, 0), axis=(0, 0, 2))
