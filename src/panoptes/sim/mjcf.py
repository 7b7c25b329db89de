"""MJCF for a robot, generated from its RobotDescription (the one geometry source).

Frames follow ``panoptes.robot.urdf``: the body of link k is parallel to the base frame at the home
pose, with its origin at the anchor of the joint it hangs on, so a camera's MuJoCo pose at home is the
description's table entry and forward kinematics agree (checked in tests to 1e-5 m). Each link gets a
box collision geom sized from ``LinkGeometry`` and shrunk where needed so every camera sits on the
surface, never inside the shell. The actuator and joint numbers are the authors' simulation
parameters (see README.md in this folder).

This module emits XML with the standard library only; building and compiling a model is ``scene.py``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from panoptes.robot.description import Camera, RobotDescription
from panoptes.robot.urdf import link_name, link_origin

CAMERA_CLEARANCE = 0.0007  # metres between a camera and the shell it rides on
_STICKER_PALETTE = (
    (0.90, 0.10, 0.10),
    (0.10, 0.55, 0.95),
    (0.98, 0.80, 0.05),
    (0.15, 0.75, 0.25),
    (0.60, 0.20, 0.80),
    (0.95, 0.45, 0.05),
)


class AppearanceKind(StrEnum):
    DEFAULT = "default"  # plain light-grey printed shell, as in the demonstrations
    STICKERS = "stickers"  # the paper's robot-appearance perturbation: coloured patches on the links
    CHECKER = "checker"  # a textured shell (builtin checker texture)


@dataclass(frozen=True, kw_only=True)
class RobotAppearance:
    kind: AppearanceKind = AppearanceKind.DEFAULT
    shell_rgba: tuple[float, float, float, float] = (0.85, 0.85, 0.82, 1.0)
    seed: int = 0  # sticker colours and places

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", AppearanceKind(self.kind))
        if len(self.shell_rgba) != 4 or not all(0 <= c <= 1 for c in self.shell_rgba):
            raise ValueError(f"shell_rgba must be 4 numbers in [0, 1], got {self.shell_rgba!r}")


@dataclass(frozen=True, kw_only=True)
class ActuatorParams:
    """Joint and servo model. Defaults are the authors' simulation parameters, except the torque
    limit: they allowed ±5 N·m, the XC330-M288 stalls at 0.93 N·m (5 V). We default to 1.5 N·m,
    enough to lift the straight arm (about 0.8 N·m at joint0) with the authors' damping, whose
    speed at a torque limit f is f / damping rad/s."""

    kp: float = 21.1
    torque_limit: float = 1.5
    damping: float = 1.084
    armature: float = 0.045
    frictionloss: float = 0.03
    friction: float = 0.3  # shell against objects (printed plastic)

    def __post_init__(self) -> None:
        for name in ("kp", "torque_limit", "damping", "armature"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ActuatorParams.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True, kw_only=True)
class RobotMJCF:
    """XML pieces a scene puts together."""

    body: ET.Element  # the <body name="base"> subtree, to go under <worldbody>
    actuators: list[ET.Element]
    assets: list[ET.Element]
    cameras: list[str] = field(default_factory=list)  # body cameras, description order


def fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z), w >= 0 (MuJoCo's order)."""
    R = np.asarray(R, dtype=float)
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def camera_element(cam: Camera, origin: np.ndarray) -> ET.Element:
    pos = np.asarray(cam.position) - origin
    return ET.Element(
        "camera",
        name=cam.name,
        pos=fmt(pos),
        quat=fmt(rotation_to_quat(cam.rotation_matrix)),
        fovy=f"{cam.fovy_deg:g}",
    )


def _link_box(desc: RobotDescription, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre (link frame), half-sizes and rotation (columns: across, along-axis, along-chain)."""
    g = desc.links
    origin = link_origin(desc, k)
    if k < desc.n_joints:
        seg = np.asarray(desc.joints[k].anchor) - origin
        length = float(np.linalg.norm(seg))
    else:  # the head: the last segment's direction, tip_offset long
        prev = origin - link_origin(desc, k - 1)
        seg = prev / np.linalg.norm(prev) * desc.tip_offset
        length = desc.tip_offset
    chain = seg / np.linalg.norm(seg)
    axis = np.asarray(desc.joints[k - 1].axis)
    axis = axis - chain * (axis @ chain)
    axis /= np.linalg.norm(axis)
    across = np.cross(axis, chain)
    rot = np.stack([across, axis, chain], axis=1)
    gap = 0.0015  # a small gap at each joint so neighbours' shells do not touch at home
    lo, hi = gap, length - gap
    half = np.array([g.width / 2, g.depth / 2, (hi - lo) / 2])
    centre = chain * (lo + hi) / 2
    # Shrink the shell so each camera on this link sits outside it (by CAMERA_CLEARANCE).
    for cam in desc.cameras:
        if cam.link != k or cam.external:
            continue
        p = rot.T @ (np.asarray(cam.position) - origin - centre)  # camera in box coordinates
        inside = np.abs(p) - half
        if np.all(inside < CAMERA_CLEARANCE):
            i = int(np.argmax(inside))  # the face it is nearest to
            if i == 2 and p[2] > 0:  # pull in the far end along the chain, keep the joint end
                lo_end = centre @ chain - half[2]
                hi_end = centre @ chain + p[2] - CAMERA_CLEARANCE
                half[2] = (hi_end - lo_end) / 2
                centre = chain * (lo_end + hi_end) / 2
            else:
                half[i] = abs(p[i]) - CAMERA_CLEARANCE
    return centre, half, rot


def _material(name: str, rgba, texture: str | None = None) -> ET.Element:
    attrs = {"name": name, "rgba": fmt(rgba), "specular": "0.2", "shininess": "0.2"}
    if texture:
        attrs["texture"] = texture
        attrs["texrepeat"] = "3 3"
    return ET.Element("material", attrs)


def robot_mjcf(
    desc: RobotDescription,
    params: ActuatorParams | None = None,
    appearance: RobotAppearance | None = None,
) -> RobotMJCF:
    params = params or ActuatorParams()
    appearance = appearance or RobotAppearance()
    rng = np.random.default_rng(appearance.seed)
    assets = [_material("shell", appearance.shell_rgba), _material("lens", (0.05, 0.05, 0.06, 1))]
    if appearance.kind is AppearanceKind.CHECKER:
        assets.insert(
            0,
            ET.Element(
                "texture",
                name="shell_checker",
                type="2d",
                builtin="checker",
                rgb1="0.9 0.9 0.9",
                rgb2="0.15 0.35 0.75",
                width="64",
                height="64",
            ),
        )
        assets[1] = _material("shell", (1, 1, 1, 1), texture="shell_checker")

    base = ET.Element("body", name=link_name(0), pos="0 0 0")
    g = desc.links
    z0 = desc.joints[0].anchor[2] if desc.n_joints else 0.03
    ET.SubElement(
        base,
        "geom",
        name="base_shell",
        type="box",
        size=fmt([g.width / 2 + 0.006, g.width / 2 + 0.006, (z0 - 0.004) / 2]),
        pos=fmt([0, 0, (z0 - 0.004) / 2]),
        material="shell",
        friction=f"{params.friction:g}",
    )
    for cam in desc.cameras:
        if cam.link == 0 and not cam.external:
            base.append(camera_element(cam, np.zeros(3)))

    parent, parent_origin = base, np.zeros(3)
    for k in range(1, desc.n_joints + 1):
        joint = desc.joints[k - 1]
        origin = link_origin(desc, k)
        body = ET.SubElement(parent, "body", name=link_name(k), pos=fmt(origin - parent_origin))
        ET.SubElement(
            body,
            "joint",
            name=joint.name,
            type="hinge",
            pos="0 0 0",
            axis=fmt(joint.axis),
            range=fmt([joint.lower, joint.upper]),
            limited="true",
            damping=f"{params.damping:g}",
            armature=f"{params.armature:g}",
            frictionloss=f"{params.frictionloss:g}",
        )
        centre, half, rot = _link_box(desc, k)
        ET.SubElement(
            body,
            "geom",
            name=f"{link_name(k)}_shell",
            type="box",
            size=fmt(half),
            pos=fmt(centre),
            quat=fmt(rotation_to_quat(rot)),
            mass=f"{g.mass:g}",
            material="shell",
            friction=f"{params.friction:g}",
        )
        for cam in desc.cameras:
            if cam.link == k and not cam.external:
                body.append(camera_element(cam, origin))
                _lens(body, cam, origin)
        if appearance.kind is AppearanceKind.STICKERS:
            _stickers(body, k, centre, half, rot, rng)
        parent, parent_origin = body, origin

    actuators = [
        ET.Element(
            "position",
            name=f"act_{j.name}",
            joint=j.name,
            kp=f"{params.kp:g}",
            ctrlrange=fmt([j.lower, j.upper]),
            ctrllimited="true",
            forcerange=fmt([-params.torque_limit, params.torque_limit]),
            forcelimited="true",
        )
        for j in desc.joints
    ]
    return RobotMJCF(
        body=base, actuators=actuators, assets=assets, cameras=[c.name for c in desc.cameras if not c.external]
    )


def _lens(body: ET.Element, cam: Camera, origin: np.ndarray) -> None:
    """A small dark disc behind each camera so other cameras see where the lenses are (visual only)."""
    R = cam.rotation_matrix
    pos = np.asarray(cam.position) - origin + R[:, 2] * 0.0009  # just behind the optical centre
    ET.SubElement(
        body,
        "geom",
        name=f"lens_{cam.name}",
        type="cylinder",
        size="0.004 0.0004",
        pos=fmt(pos),
        quat=fmt(rotation_to_quat(R)),
        material="lens",
        contype="0",
        conaffinity="0",
        group="1",
        mass="0",
    )


def _stickers(body: ET.Element, k: int, centre, half, rot, rng: np.random.Generator) -> None:
    """Two coloured patches per link on the faces without cameras (those along the joint axis)."""
    for side in (-1.0, 1.0):
        rgb = _STICKER_PALETTE[int(rng.integers(len(_STICKER_PALETTE)))]
        along = rng.uniform(-0.4, 0.4) * half[2]
        local = np.array([rng.uniform(-0.3, 0.3) * half[0], side * (half[1] + 0.0004), along])
        ET.SubElement(
            body,
            "geom",
            name=f"sticker_{k}_{int(side > 0)}",
            type="box",
            size=fmt([half[0] * 0.6, 0.0003, half[2] * 0.45]),
            pos=fmt(centre + rot @ local),
            quat=fmt(rotation_to_quat(rot)),
            rgba=fmt([*rgb, 1.0]),
            contype="0",
            conaffinity="0",
            group="1",
            mass="0",
        )
