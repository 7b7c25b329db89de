"""Robot descriptions by name: the registry holds factories returning a RobotDescription."""

from panoptes.catalogue import robots
from panoptes.robot.description import RobotDescription


def get_robot(name: str) -> RobotDescription:
    return robots.get(name)()
