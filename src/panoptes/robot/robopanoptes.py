"""The RoboPanoptes description: 9 joints, 21 body cameras and one external top-down camera.

The numbers are data: ``layouts/robopanoptes.yaml`` (from docs/robot.md). This module only
registers that file under the name ``robopanoptes``.
"""

from __future__ import annotations

from panoptes.robot.description import RobotDescription
from panoptes.robot.layout import LAYOUTS, load_description, register_layout

LAYOUT = LAYOUTS / "robopanoptes.yaml"

register_layout("robopanoptes", LAYOUT)


def robopanoptes() -> RobotDescription:
    return load_description(LAYOUT)
