"""Robot descriptions by name or by layout file: the registry holds factories returning a RobotDescription."""

from panoptes.catalogue import robots
from panoptes.robot.description import RobotDescription
from panoptes.robot.layout import is_layout_path, load_description


def get_robot(name: str) -> RobotDescription:
    """A registered robot (``robopanoptes``), or a layout file loaded by path (``.yaml``/``.yml``)."""
    if is_layout_path(name):
        return load_description(name)
    return robots.get(name)()
