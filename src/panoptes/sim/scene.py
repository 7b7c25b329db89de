"""A MuJoCo scene: the table, lights, the external cameras, the robot, and whatever a task adds.

``SceneBuilder`` assembles MJCF from parts (the robot comes from ``mjcf.robot_mjcf``, objects from
the task) and compiles it. Shadows are off by default: on a CPU they cost 5-8x in rendering time
(docs/environment.md). The headlight is off too, so every camera is lit by the same scene lights
and the renderer can draw all cameras from one scene update.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoptes.robot.description import RobotDescription
from panoptes.sim.backend import import_mujoco
from panoptes.sim.mjcf import ActuatorParams, RobotAppearance, camera_element, fmt, robot_mjcf

TABLE_HALF = 0.6  # metres; the table top is z = 0, the robot base sits at the origin


@dataclass(frozen=True, kw_only=True)
class SceneOptions:
    timestep: float = 1.0 / 600.0  # 20 physics steps per 30 Hz control tick
    shadows: bool = False
    shadow_size: int = 512  # shadow map side when shadows are on (2048 costs about 7x on a CPU)
    table_rgba: tuple[float, float, float, float] = (0.55, 0.45, 0.35, 1.0)
    table_friction: float = 0.4
    max_render_size: int = 640  # initial offscreen buffer side; the renderer enlarges it when its tiles need more

    def __post_init__(self) -> None:
        if not 0 < self.timestep <= 0.01:
            raise ValueError(f"timestep must be in (0, 0.01] s, got {self.timestep}")
        if self.shadow_size < 64:
            raise ValueError(f"shadow_size must be >= 64, got {self.shadow_size}")


@dataclass(kw_only=True)
class SceneBuilder:
    """Collects MJCF parts; ``to_xml()`` writes the scene, ``compile()`` builds the MjModel."""

    robot: RobotDescription
    actuators: ActuatorParams = field(default_factory=ActuatorParams)
    appearance: RobotAppearance = field(default_factory=RobotAppearance)
    options: SceneOptions = field(default_factory=SceneOptions)
    name: str = "scene"

    def __post_init__(self) -> None:
        self.assets: list[ET.Element] = []
        self.bodies: list[ET.Element] = []
        self.excludes: list[tuple[str, str]] = []
        self.extra_actuators: list[ET.Element] = []
        self._names: set[str] = set()

    # ---- parts a task adds ------------------------------------------------------------------------
    def material(self, name: str, rgba, **attrs: Any) -> str:
        self._unique(f"material:{name}")
        self.assets.append(ET.Element("material", {"name": name, "rgba": fmt(rgba), **attrs}))
        return name

    def texture(self, name: str, **attrs: Any) -> str:
        self._unique(f"texture:{name}")
        self.assets.append(ET.Element("texture", {"name": name, **{k: str(v) for k, v in attrs.items()}}))
        return name

    def body(self, name: str, pos=(0, 0, 0), **attrs: Any) -> ET.Element:
        """A new top-level body (child of the world)."""
        self._unique(f"body:{name}")
        el = ET.Element("body", {"name": name, "pos": fmt(pos), **{k: str(v) for k, v in attrs.items()}})
        self.bodies.append(el)
        return el

    def exclude(self, body1: str, body2: str) -> None:
        self.excludes.append((body1, body2))

    def _unique(self, key: str) -> None:
        if key in self._names:
            raise ValueError(f"scene {self.name!r} already has {key}; names must be unique")
        self._names.add(key)

    # ---- output ---------------------------------------------------------------------------------
    def to_xml(self) -> str:
        o = self.options
        robot = robot_mjcf(self.robot, self.actuators, self.appearance)
        root = ET.Element("mujoco", model=self.name)
        ET.SubElement(root, "compiler", angle="radian", autolimits="true")
        ET.SubElement(root, "option", timestep=f"{o.timestep:.9g}", integrator="implicitfast", cone="elliptic")
        ET.SubElement(root, "statistic", extent="1", center="0 0 0.15")
        visual = ET.SubElement(root, "visual")
        ET.SubElement(visual, "global", offwidth=str(o.max_render_size), offheight=str(o.max_render_size))
        ET.SubElement(visual, "quality", shadowsize=str(o.shadow_size if o.shadows else 0))
        ET.SubElement(visual, "map", znear="0.002", zfar="10")
        ET.SubElement(visual, "headlight", active="0", ambient="0 0 0", diffuse="0 0 0", specular="0 0 0")
        asset = ET.SubElement(root, "asset")
        ET.SubElement(
            asset, "texture", name="table_grain", type="2d", builtin="flat", rgb1=fmt(o.table_rgba[:3]),
            rgb2=fmt(np.asarray(o.table_rgba[:3]) * 0.9), mark="random", random="0.05", width="256", height="256",
        )  # fmt: skip
        ET.SubElement(asset, "material", name="table", texture="table_grain", texrepeat="4 4", specular="0.1")
        for el in robot.assets + self.assets:
            asset.append(el)
        world = ET.SubElement(root, "worldbody")
        cast = "true" if o.shadows else "false"
        ET.SubElement(world, "light", name="key", pos="0.3 -0.4 1.6", dir="-0.2 0.25 -1", directional="true",
                      diffuse="0.75 0.75 0.75", ambient="0.35 0.35 0.35", specular="0.1 0.1 0.1", castshadow=cast)  # fmt: skip
        ET.SubElement(world, "light", name="fill", pos="-0.5 0.5 1.0", dir="0.5 -0.5 -1", directional="true",
                      diffuse="0.3 0.3 0.3", specular="0 0 0", castshadow="false")  # fmt: skip
        ET.SubElement(
            world, "geom", name="table", type="plane", size=fmt([TABLE_HALF, TABLE_HALF, 0.01]),
            material="table", friction=f"{o.table_friction:g}",
        )  # fmt: skip
        for cam in self.robot.external_cameras:  # the base frame is the world frame
            world.append(camera_element(cam, np.zeros(3)))
        world.append(robot.body)
        for el in self.bodies:
            world.append(el)
        # The base is welded to the world, so MuJoCo's parent-child filter does not cover link1.
        excludes = [("base", "link1"), *self.excludes] if self.robot.n_joints else self.excludes
        if excludes:
            contact = ET.SubElement(root, "contact")
            for b1, b2 in excludes:
                ET.SubElement(contact, "exclude", body1=b1, body2=b2)
        act = ET.SubElement(root, "actuator")
        for el in robot.actuators + self.extra_actuators:
            act.append(el)
        ET.indent(root)
        return ET.tostring(root, encoding="unicode")

    def compile(self):
        mujoco = import_mujoco()
        xml = self.to_xml()
        try:
            return mujoco.MjModel.from_xml_string(xml)
        except ValueError as e:
            raise ValueError(f"scene {self.name!r} does not compile: {e}") from e


def mujoco_warnings(data) -> dict[str, int]:
    """Every MuJoCo warning raised so far in ``data`` (name -> count); empty when clean."""
    mujoco = import_mujoco()
    out = {}
    for name, w in mujoco.mjtWarning.__members__.items():
        if name == "mjNWARNING":
            continue
        n = int(data.warning[int(w)].number)
        if n:
            out[name] = n
    return out
