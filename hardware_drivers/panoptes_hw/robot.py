"""The real RoboPanoptes behind panoptes' runtime interfaces: a ``FrameSource`` (the camera rig), a
``JointSource`` and a ``JointSink`` (the follower arm). The rollout runner drives this exactly as
it drives the simulator."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from panoptes.interfaces import Clock, Frame, FrameSource, JointState
from panoptes.robot.description import RobotDescription
from panoptes.robot.registry import get_robot
from panoptes_hw.cameras.rig import CameraRig
from panoptes_hw.config import HardwareConfig
from panoptes_hw.dynamixel.arm import DynamixelArm


class PanoptesRobot:
    """Use as a context manager: cameras up, follower connected and holding its pose; on exit the
    follower's torque goes off first, then the cameras stop."""

    def __init__(
        self,
        config: HardwareConfig,
        robot: RobotDescription | None = None,
        *,
        follower: DynamixelArm | None = None,
        cameras: FrameSource | None = None,
    ) -> None:
        self.description = robot if robot is not None else get_robot(config.robot)
        config.check(self.description)
        self.config = config
        self.follower = follower if follower is not None else DynamixelArm(config.follower, self.description)
        self.cameras = cameras if cameras is not None else CameraRig(config.cameras)

    @property
    def camera_names(self) -> Sequence[str]:
        return self.cameras.camera_names

    def latest_frames(self) -> list[Frame]:
        return self.cameras.latest_frames()

    def read_joints(self) -> JointState:
        return self.follower.read_joints()

    def command_joints(self, target: np.ndarray) -> None:
        self.follower.command_joints(target)

    def move_to_start(self, clock: Clock, pose: Sequence[float] | None = None) -> None:
        """Slowly (``approach_velocity``) to ``pose``, by default the config's start pose or home."""
        if pose is None:
            pose = self.config.rollout.start_pose or (0.0,) * self.description.n_joints
        self.follower.approach(np.asarray(pose, dtype=np.float64), clock)

    def connect(self) -> None:
        if hasattr(self.cameras, "connect"):
            self.cameras.connect()
        try:
            self.follower.connect()
            self.follower.enable_torque()
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        try:
            self.follower.disconnect()
        finally:
            if hasattr(self.cameras, "disconnect"):
                self.cameras.disconnect()

    def __enter__(self) -> PanoptesRobot:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()
