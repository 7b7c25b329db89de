"""Robot description and forward kinematics against docs/robot.md's tables and an independent computation."""

import numpy as np
import pytest
import torch

from panoptes.robot import get_robot
from panoptes.robot.kinematics import CameraKinematics, rotation_from_6d, rotation_to_6d

# docs/robot.md, "Camera frames at the home pose": policy index, position, R rows.
HOME_TABLE = """
-0.0020 0 0.4347 | -1 0 0; 0 1 0; 0 0 -1
0.0181 -0.0085 0.4300 | 0.0000 0.8870 -0.4617; -1.0000 0.0000 0.0000; 0.0000 0.4617 0.8870
-0.0181 -0.0085 0.4300 | 0.0000 0.8870 0.4617; -1.0000 0.0000 0.0000; 0.0000 -0.4617 0.8870
0.0086 -0.0180 0.4300 | 1 0 0; 0 0.9241 0.3822; 0 -0.3822 0.9241
0.0086 0.0180 0.4300 | 1 0 0; 0 0.9241 -0.3822; 0 0.3822 0.9241
0.0184 0.0086 0.3881 | 0 0 -1; -1 0 0; 0 1 0
0.0184 -0.0086 0.2931 | 0 0 -1; -1 0 0; 0 1 0
0.0184 0.0086 0.1981 | 0 0 -1; -1 0 0; 0 1 0
0.0184 -0.0086 0.1031 | 0 0 -1; -1 0 0; 0 1 0
-0.0184 0.0086 0.3881 | 0 0 1; 1 0 0; 0 1 0
-0.0184 -0.0086 0.2931 | 0 0 1; 1 0 0; 0 1 0
-0.0184 0.0086 0.1981 | 0 0 1; 1 0 0; 0 1 0
-0.0184 -0.0086 0.1031 | 0 0 1; 1 0 0; 0 1 0
-0.0086 -0.0184 0.3406 | -1 0 0; 0 0 1; 0 1 0
0.0086 -0.0184 0.2456 | -1 0 0; 0 0 1; 0 1 0
-0.0086 -0.0184 0.1506 | -1 0 0; 0 0 1; 0 1 0
0.0086 -0.0184 0.0556 | -1 0 0; 0 0 1; 0 1 0
-0.0086 0.0184 0.3406 | 1 0 0; 0 0 -1; 0 1 0
0.0086 0.0184 0.2456 | 1 0 0; 0 0 -1; 0 1 0
-0.0086 0.0184 0.1506 | 1 0 0; 0 0 -1; 0 1 0
0.0086 0.0184 0.0556 | 1 0 0; 0 0 -1; 0 1 0
"""
# docs/robot.md joint table: anchor height, world axis at home.
JOINTS = [(0.0305 + 0.0475 * i, (1, 0, 0) if i % 2 == 0 else (0, -1, 0)) for i in range(9)]


def parse_table():
    rows = []
    for line in HOME_TABLE.strip().splitlines():
        pos, rot = line.split("|")
        rows.append((np.array(pos.split(), float), np.array([r.split() for r in rot.split(";")], float)))
    return rows


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture(scope="module")
def fk64(robot):
    return CameraKinematics(robot, [c.name for c in robot.body_cameras]).to(torch.float64)


def test_description_counts(robot):
    assert (
        robot.n_joints == 9
        and len(robot.body_cameras) == 21
        and [c.name for c in robot.external_cameras] == ["top_down"]
    )
    assert np.allclose(robot.joint_limits, [[-np.pi / 2, np.pi / 2]] * 9)


def test_home_pose_matches_robot_md(fk64):
    m = fk64.matrices(torch.zeros(9, dtype=torch.float64)).numpy()
    for k, (pos, R) in enumerate(parse_table()):
        assert np.abs(m[k, :3, 3] - pos).max() < 1e-4, k
        assert np.abs(m[k, :3, :3] - R).max() < 2e-4, k  # the table has 4 decimals
        # optical axis is -z
        assert np.allclose(-m[k, :3, 2], -R[:, 2], atol=2e-4)


def rodrigues(axis, angle):
    a = np.asarray(axis, float)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def independent_fk(q, link, pos, R):
    """Product of exponentials: rotate about each joint's home axis through its home anchor, base outwards."""
    T = np.eye(4)
    for i in range(link):
        z, axis = JOINTS[i]
        E = np.eye(4)
        E[:3, :3] = rodrigues(axis, q[i])
        p = np.array([0, 0, z])
        E[:3, 3] = p - E[:3, :3] @ p
        T = T @ E
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, pos
    return T @ H


def test_bent_pose_matches_independent_computation(robot, fk64):
    rng = np.random.default_rng(0)
    links = [c.link for c in robot.body_cameras]
    for _ in range(3):
        q = rng.uniform(-1.5, 1.5, size=9)
        m = fk64.matrices(torch.tensor(q)).numpy()
        for k in range(len(links)):
            ref = independent_fk(q, links[k], robot.body_cameras[k].position, robot.body_cameras[k].rotation_matrix)
            assert np.abs(m[k, :3, 3] - ref[:3, 3]).max() < 1e-6
            assert np.abs(m[k, :3, :3] - ref[:3, :3]).max() < 1e-6


def test_batched_shapes_and_6d_flattening(robot):
    fk = CameraKinematics(robot)
    poses = fk(torch.zeros(4, 2, 9))
    assert poses.shape == (4, 2, len(robot.cameras), 9)
    R = torch.tensor([[0.0, 0, -1], [-1, 0, 0], [0, 1, 0]])
    # column-major: first column, then second column
    assert rotation_to_6d(R).tolist() == [0.0, -1.0, 0.0, 0.0, 0.0, 1.0]
    assert torch.allclose(rotation_from_6d(rotation_to_6d(R)), R)


def test_static_camera_does_not_move(robot):
    fk = CameraKinematics(robot, ["top_down"]).to(torch.float64)
    a = fk(torch.zeros(9, dtype=torch.float64))
    b = fk(torch.full((9,), 0.7, dtype=torch.float64))
    assert torch.allclose(a, b)


def test_wrong_joint_count_raises(robot):
    with pytest.raises(ValueError, match="expected 9 joint angles"):
        CameraKinematics(robot)(torch.zeros(3, 8))


def test_description_id_is_stable_and_geometry_sensitive(robot):
    import dataclasses

    assert robot.description_id == get_robot("robopanoptes").description_id
    moved = dataclasses.replace(robot, tip_offset=robot.tip_offset + 0.01)
    assert moved.description_id != robot.description_id
