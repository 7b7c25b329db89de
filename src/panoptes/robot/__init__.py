"""Robot descriptions, their URDF emitter and forward kinematics."""

from panoptes.robot.description import Camera, Joint, LinkGeometry, RobotDescription
from panoptes.robot.registry import get_robot, robots

__all__ = ["Camera", "Joint", "LinkGeometry", "RobotDescription", "get_robot", "robots"]
