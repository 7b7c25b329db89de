"""Observation variants: which cameras a policy sees, and where their poses come from.

The paper's baselines (docs/robot.md): whole-body (21 body cameras), head (the tip camera), neck (four
cameras) and top-down (one static external camera). For ``neck`` the paper does not say which four;
we use the four head cameras around the lower part of the head (front, back, left, right), the ring
just above the last joint, which is what "neck" most plausibly names on a snake whose tip is its head.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from panoptes.catalogue import observations
from panoptes.robot.description import RobotDescription


class PoseSource(StrEnum):
    FK = "fk"  # from forward kinematics of the current joint angles
    STATIC = "static"  # fixed in the world (external cameras)


@dataclass(frozen=True, kw_only=True)
class ObservationVariant:
    name: str
    cameras: tuple[str, ...]  # fixed names; empty for whole-body. ``cameras_for(robot)`` is what to use
    pose_source: PoseSource
    paper_row: str
    every_body_camera: bool = False  # whole-body: all of the robot's body cameras, whatever its layout

    def cameras_for(self, robot: RobotDescription) -> tuple[str, ...]:
        """The camera names this variant sees on ``robot``, in policy order."""
        return tuple(c.name for c in robot.body_cameras) if self.every_body_camera else self.cameras

    def check(self, robot: RobotDescription) -> None:
        for c in self.cameras_for(robot):
            robot.camera(c)  # raises with the robot's camera names


def _variant(name: str, cameras, pose_source: PoseSource, paper_row: str, **kw) -> ObservationVariant:
    v = ObservationVariant(name=name, cameras=tuple(cameras), pose_source=pose_source, paper_row=paper_row, **kw)
    observations.add(name, v)
    return v


WHOLE_BODY = _variant("whole-body", (), PoseSource.FK, "RoboPanoptes (all 21 body cameras)", every_body_camera=True)
HEAD = _variant("head", ("head_tip",), PoseSource.FK, "Head Camera")
NECK = _variant("neck", ("head_front", "head_back", "head_left", "head_right"), PoseSource.FK, "Neck Cameras")
TOP_DOWN = _variant("top-down", ("top_down",), PoseSource.STATIC, "Top-down Camera")


def get_variant(name: str) -> ObservationVariant:
    return observations.get(name)
