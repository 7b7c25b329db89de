"""Robot descriptions, their URDF emitter and forward kinematics."""

from panoptes.catalogue import robots
from panoptes.robot.description import Camera, Joint, LinkGeometry, RobotDescription
from panoptes.robot.registry import get_robot

__all__ = ["Camera", "Joint", "LinkGeometry", "RobotDescription", "get_robot", "robots"]
