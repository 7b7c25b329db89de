"""The robot registry: descriptions by name (a factory returning a RobotDescription)."""

from collections.abc import Callable

from panoptes.registry import Registry
from panoptes.robot.description import RobotDescription

robots: Registry[Callable[[], RobotDescription]] = Registry("robots", "robot")


def get_robot(name: str) -> RobotDescription:
    import panoptes.robot.robopanoptes  # noqa: F401  (registers the built-in robot)

    return robots.get(name)()
