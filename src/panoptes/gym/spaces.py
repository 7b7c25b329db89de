"""The observation and action spaces, and the names of the observation's keys.

The keys follow the raw convention of LeRobot's Gymnasium environments (gym-pusht, gym-aloha): a
``pixels`` dict of camera images and an ``agent_pos`` vector. LeRobot's evaluation turns them into
``observation.images.<camera>`` and ``observation.state`` itself, and passes further array keys
through as ``observation.<key>``; Stable-Baselines3 and Gymnasium's wrappers take the nested ``Dict``
as it is. ``camera_pose`` and ``camera_valid`` are what a whole-body policy needs besides: every
camera's pose from forward kinematics and whether its frame arrived.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Final

import numpy as np

from panoptes.keys import CAMERA_VALID
from panoptes.robot.description import RobotDescription

PIXELS: Final = "pixels"  # {camera: uint8 (H, W, 3) RGB}, in the observation's camera order
AGENT_POS: Final = "agent_pos"  # float32 (J,): the follower's joints, model radians
CAMERA_POSE: Final = "camera_pose"  # float32 (N_cam, 9): position (m) + 6-D rotation, base frame
__all__ = ["AGENT_POS", "CAMERA_POSE", "CAMERA_VALID", "PIXELS", "action_space", "observation_space"]

# Bounds of the spaces (what Gymnasium's checker and vector batching read; nothing is clipped to them).
JOINT_SLACK = 0.25  # rad: contacts can push a limited joint a little past its limit (soft constraints)
POSITION_BOUND = 2.0  # m: the robot is under half a metre long, its top-down camera 1.1 m up
ROTATION_BOUND = 1.0 + 1e-5  # 6-D rotation entries are unit-vector components; float32 FK can round past 1


def action_space(robot: RobotDescription):
    """The joint targets (J,) in model radians, inside the joint limits (as sim eval clips them)."""
    from gymnasium import spaces

    limits = robot.joint_limits.astype(np.float32)
    return spaces.Box(low=limits[:, 0], high=limits[:, 1], dtype=np.float32)


def observation_space(robot: RobotDescription, cameras: Sequence[str], width: int, height: int):
    from gymnasium import spaces

    from panoptes.robot.kinematics import POSE_DIM  # imports torch: only when an environment is made

    limits = robot.joint_limits.astype(np.float32)
    n = len(cameras)
    pose_low = np.array([-POSITION_BOUND] * 3 + [-ROTATION_BOUND] * (POSE_DIM - 3), np.float32)
    pixels = OrderedDict(
        (name, spaces.Box(low=0, high=255, shape=(height, width, 3), dtype=np.uint8)) for name in cameras
    )
    return spaces.Dict(
        OrderedDict(
            [
                (PIXELS, spaces.Dict(pixels)),
                (
                    AGENT_POS,
                    spaces.Box(low=limits[:, 0] - JOINT_SLACK, high=limits[:, 1] + JOINT_SLACK, dtype=np.float32),
                ),  # fmt: skip
                (
                    CAMERA_POSE,
                    spaces.Box(low=np.tile(pose_low, (n, 1)), high=-np.tile(pose_low, (n, 1)), dtype=np.float32),
                ),  # fmt: skip
                (CAMERA_VALID, spaces.MultiBinary(n)),
            ]
        )
    )
