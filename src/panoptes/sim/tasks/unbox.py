"""Unboxing (paper: enter a box through a side hole, drag it closer, lift and slide the lid).

A box with a hole in the side facing the robot and a loose lid with a small handle on top is placed
at a random place around the robot. Success, as in the paper, is binary: the lid is off the box,
meaning the lid's centre has left the box's outline (or the lid has fallen to the table).

Simplified: our scripted expert does not enter the hole or drag the box; it arches over and pushes
the lid off sideways by its handle with the head. The hole is modelled (a policy could use it).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from panoptes.sim.mjcf import fmt
from panoptes.sim.scene import SceneBuilder
from panoptes.sim.tasks.base import (
    ShapeSet,
    SimTask,
    TaskOptions,
    TaskScore,
    free_body_qpos_address,
    palette_colours,
    yaw_quat,
)

BOX_HALF = 0.06  # outer half side, metres
BOX_HEIGHT = 0.07
WALL = 0.008
HOLE_HALF_WIDTH = 0.03
HOLE_HEIGHT = 0.045
LID_HALF = 0.065
LID_T = 0.008
KNOB_HALF = (0.012, 0.012, 0.015)


@dataclass(frozen=True, kw_only=True)
class UnboxOptions(TaskOptions):
    episode_seconds: float = 20.0
    radius: tuple[float, float] = (0.22, 0.28)  # box centre distance from the base
    yaw_jitter: float = 0.3  # radians the hole may turn away from facing the robot

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "radius", tuple(float(r) for r in self.radius))
        if not 0.15 <= self.radius[0] <= self.radius[1] <= 0.32:
            raise ValueError(f"radius must lie within the reach, 0.15 <= r0 <= r1 <= 0.32, got {self.radius}")


class UnboxTask(SimTask):
    name = "unbox"
    paper_row = "Unboxing"
    options_type = UnboxOptions
    options: UnboxOptions

    def build(self, scene: SceneBuilder) -> None:
        scene.material("cardboard", (0.72, 0.56, 0.38, 1))
        scene.material("lid", (0.62, 0.47, 0.30, 1))
        box = scene.body("box", pos=(0.3, 0, 0))
        ET.SubElement(box, "freejoint")
        h, t = BOX_HALF, WALL
        walls = [  # (half sizes, centre) in the box frame; +x points away from the robot
            ((h, h, t / 2), (0, 0, t / 2)),  # floor
            ((t / 2, h, BOX_HEIGHT / 2), (h - t / 2, 0, BOX_HEIGHT / 2)),  # far wall
            ((h, t / 2, BOX_HEIGHT / 2), (0, h - t / 2, BOX_HEIGHT / 2)),
            ((h, t / 2, BOX_HEIGHT / 2), (0, -(h - t / 2), BOX_HEIGHT / 2)),
        ]
        side = (h - HOLE_HALF_WIDTH) / 2  # near wall: two pillars and a lintel around the hole
        for sgn in (-1, 1):
            walls.append(
                ((t / 2, side, BOX_HEIGHT / 2), (-(h - t / 2), sgn * (HOLE_HALF_WIDTH + side), BOX_HEIGHT / 2))
            )
        lintel = (BOX_HEIGHT - HOLE_HEIGHT) / 2
        walls.append(((t / 2, HOLE_HALF_WIDTH, lintel), (-(h - t / 2), 0, HOLE_HEIGHT + lintel)))
        for i, (size, pos) in enumerate(walls):
            ET.SubElement(box, "geom", name=f"box_wall{i}", type="box", size=fmt(size), pos=fmt(pos),
                          material="cardboard", mass="0.02", friction="0.5")  # fmt: skip
        lid = scene.body("lid", pos=(0.3, 0, BOX_HEIGHT + LID_T / 2 + 0.001))
        ET.SubElement(lid, "freejoint")
        ET.SubElement(lid, "geom", name="lid_plate", type="box", size=fmt([LID_HALF, LID_HALF, LID_T / 2]),
                      material="lid", mass="0.025", friction="0.4")  # fmt: skip
        knob = ("cylinder", fmt([KNOB_HALF[0], KNOB_HALF[2]])) if self.options.shapes is ShapeSet.UNSEEN else (
            "box", fmt(KNOB_HALF))  # fmt: skip
        ET.SubElement(lid, "geom", name="lid_knob", type=knob[0], size=knob[1], rgba="0.8 0.2 0.1 1",
                      pos=fmt([0, 0, LID_T / 2 + KNOB_HALF[2]]), mass="0.005", friction="0.8")  # fmt: skip

    def reset(self, model, data, rng: np.random.Generator) -> None:
        from panoptes.sim.backend import import_mujoco

        mj = import_mujoco()
        o = self.options
        r = float(rng.uniform(*o.radius))
        phi = float(rng.uniform(-np.pi, np.pi))
        yaw = phi + float(rng.uniform(-o.yaw_jitter, o.yaw_jitter))
        centre = np.array([r * np.cos(phi), r * np.sin(phi)])
        a = free_body_qpos_address(model, "box")
        data.qpos[a : a + 3] = (*centre, 0.0005)
        data.qpos[a + 3 : a + 7] = yaw_quat(yaw)
        a = free_body_qpos_address(model, "lid")
        data.qpos[a : a + 3] = (*centre, BOX_HEIGHT + LID_T / 2 + 0.001)
        data.qpos[a + 3 : a + 7] = yaw_quat(yaw)
        gid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, "lid_knob")
        colours = palette_colours(o.palette)
        model.geom_rgba[gid, :3] = colours[int(rng.integers(len(colours)))]
        self._box = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, "box")
        self._lid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, "lid")

    def box_pose(self, data) -> tuple[np.ndarray, float]:
        R = data.xmat[self._box].reshape(3, 3)
        return data.xpos[self._box].copy(), float(np.arctan2(R[1, 0], R[0, 0]))

    def lid_position(self, data) -> np.ndarray:
        return data.xpos[self._lid].copy()

    def lid_off(self, data) -> bool:
        centre, yaw = self.box_pose(data)
        lid = self.lid_position(data)
        c, s = np.cos(yaw), np.sin(yaw)
        d = lid[:2] - centre[:2]
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        return bool(np.max(np.abs(local)) > BOX_HALF or lid[2] < BOX_HEIGHT - 0.03)

    def score(self, model, data) -> TaskScore:
        off = self.lid_off(data)
        return TaskScore(score=float(off), success=off, info={})
