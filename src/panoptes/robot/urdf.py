"""Emit a URDF from a RobotDescription (for pytorch-kinematics).

Every link frame is parallel to the base frame at the home pose, with its origin at the anchor of the
joint it hangs on; each camera is a fixed child frame. So the home pose reproduces the description
exactly, and joint k rotates about its described axis through its described anchor.
"""

from __future__ import annotations

import math

import numpy as np

from panoptes.robot.description import RobotDescription


def rotation_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF fixed-axis roll/pitch/yaw with R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    R = np.asarray(R, dtype=float)
    sy = -R[2, 0]
    if abs(sy) < 1 - 1e-9:
        pitch = math.asin(sy)
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: fold roll into yaw
        pitch = math.copysign(math.pi / 2, sy)
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return roll, pitch, yaw


def link_name(k: int) -> str:
    return "base" if k == 0 else f"link{k}"


def link_origin(desc: RobotDescription, k: int) -> np.ndarray:
    """Home-pose origin of link k in the base frame: the anchor of the joint it hangs on."""
    return np.zeros(3) if k == 0 else np.asarray(desc.joints[k - 1].anchor)


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def to_urdf(desc: RobotDescription) -> str:
    lines = [f'<robot name="{desc.name}">', '  <link name="base"/>']
    for k, joint in enumerate(desc.joints, start=1):
        parent, child = link_name(k - 1), link_name(k)
        offset = link_origin(desc, k) - link_origin(desc, k - 1)
        lines += [
            f'  <link name="{child}"/>',
            f'  <joint name="{joint.name}" type="revolute">',
            f'    <parent link="{parent}"/><child link="{child}"/>',
            f'    <origin xyz="{_fmt(offset)}" rpy="0 0 0"/>',
            f'    <axis xyz="{_fmt(joint.axis)}"/>',
            f'    <limit lower="{joint.lower!r}" upper="{joint.upper!r}" effort="1" velocity="8"/>',
            "  </joint>",
        ]
    for cam in desc.cameras:
        offset = np.asarray(cam.position) - link_origin(desc, cam.link)
        lines += [
            f'  <link name="cam_{cam.name}"/>',
            f'  <joint name="mount_{cam.name}" type="fixed">',
            f'    <parent link="{link_name(cam.link)}"/><child link="cam_{cam.name}"/>',
            f'    <origin xyz="{_fmt(offset)}" rpy="{_fmt(rotation_to_rpy(cam.rotation_matrix))}"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
