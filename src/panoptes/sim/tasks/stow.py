"""Stowing (paper: open a drawer by its handle, put two shoes in, close it).

Simplified, and said so here: the drawer starts open (the expert does not pull the handle), the two
"shoes" are blocks beside the open drawer, and the drawer is a tray without side walls whose floor is
flush with the table, so the blocks are pushed in from the side rather than lifted over a wall.
Success is the paper's: both objects inside the drawer and the drawer closed (within 1.5 cm).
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

TRAY_LENGTH = 0.15  # along the drawer's axis (radially outward)
TRAY_HALF_WIDTH = 0.075
PANEL_HEIGHT = 0.06
CABINET_HEIGHT = 0.075
OPEN = 0.12  # how far the drawer starts pulled out
CLOSED_TOLERANCE = 0.015
OBJECT_HALF = 0.015


@dataclass(frozen=True, kw_only=True)
class StowOptions(TaskOptions):
    episode_seconds: float = 30.0
    front_radius: tuple[float, float] = (0.31, 0.33)  # distance of the cabinet's front from the base

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "front_radius", tuple(float(r) for r in self.front_radius))


class StowTask(SimTask):
    name = "stow"
    paper_row = "Stowing"
    options_type = StowOptions
    options: StowOptions

    def build(self, scene: SceneBuilder) -> None:
        scene.material("cabinet", (0.30, 0.33, 0.38, 1))
        scene.material("drawer", (0.80, 0.78, 0.72, 1))
        cab = scene.body("cabinet", pos=(0.3, 0, 0))  # frame: x outward, origin at the front face
        w = TRAY_HALF_WIDTH + 0.012
        depth = TRAY_LENGTH + 0.015
        for name, size, pos in (
            ("cabinet_top", (depth / 2, w, 0.004), (depth / 2, 0, CABINET_HEIGHT - 0.004)),
            ("cabinet_left", (depth / 2, 0.005, CABINET_HEIGHT / 2), (depth / 2, w, CABINET_HEIGHT / 2)),
            ("cabinet_right", (depth / 2, 0.005, CABINET_HEIGHT / 2), (depth / 2, -w, CABINET_HEIGHT / 2)),
            ("cabinet_back", (0.005, w, CABINET_HEIGHT / 2), (depth + 0.005, 0, CABINET_HEIGHT / 2)),
        ):
            ET.SubElement(cab, "geom", name=name, type="box", size=fmt(size), pos=fmt(pos), material="cabinet")
        drawer = ET.SubElement(cab, "body", name="drawer", pos="0 0 0")
        ET.SubElement(drawer, "joint", name="drawer_slide", type="slide", axis="1 0 0", range=fmt([-OPEN - 0.01, 0]),
                      damping="3", frictionloss="0.2", armature="0.05")  # fmt: skip
        L, W = TRAY_LENGTH, TRAY_HALF_WIDTH
        for name, size, pos in (
            ("drawer_floor", (L / 2, W, 0.003), (L / 2, 0, -0.003)),  # top flush with the table
            ("drawer_front", (0.005, W, PANEL_HEIGHT / 2), (-0.005, 0, PANEL_HEIGHT / 2)),
            ("drawer_back", (0.005, W, 0.02), (L - 0.005, 0, 0.02)),
        ):
            ET.SubElement(drawer, "geom", name=name, type="box", size=fmt(size), pos=fmt(pos), material="drawer",
                          mass="0.05", friction="0.5")  # fmt: skip
        ET.SubElement(drawer, "geom", name="drawer_handle", type="box", size="0.008 0.025 0.006",
                      pos=fmt([-0.018, 0, PANEL_HEIGHT * 0.7]), rgba="0.2 0.2 0.2 1", mass="0.01")  # fmt: skip
        scene.exclude("world", "drawer")  # the floor slides in a slot in the table
        for i in range(2):
            body = scene.body(f"item{i}", pos=(-0.4, 0.1 * i, OBJECT_HALF))
            ET.SubElement(body, "freejoint")
            shape = ("cylinder", fmt([OBJECT_HALF, OBJECT_HALF])) if self.options.shapes is ShapeSet.UNSEEN else (
                "box", fmt([OBJECT_HALF] * 3))  # fmt: skip
            ET.SubElement(body, "geom", name=f"item{i}_geom", type=shape[0], size=shape[1], mass="0.02",
                          friction="0.4 0.005 0.0001", condim="4", rgba="0.8 0.2 0.1 1")  # fmt: skip

    def reset(self, model, data, rng: np.random.Generator) -> None:
        from panoptes.sim.backend import import_mujoco

        mj = import_mujoco()
        o = self.options
        phi = float(rng.uniform(-np.pi, np.pi))
        front = float(rng.uniform(*o.front_radius))
        cab = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, "cabinet")
        model.body_pos[cab] = (front * np.cos(phi), front * np.sin(phi), 0.0)
        model.body_quat[cab] = yaw_quat(phi)
        jid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_JOINT, "drawer_slide")
        data.qpos[model.jnt_qposadr[jid]] = -OPEN
        self._slide = int(model.jnt_qposadr[jid])
        self._frame = (front, phi)
        sides = [-1, 1] if rng.random() < 0.5 else [1, -1]
        if rng.random() < 0.3:
            sides = [sides[0], sides[0]]
        colours = palette_colours(o.palette)
        self._items = []
        for i in range(2):
            # Beside the drawer's open part, 4-5 cm clear of its edge.
            x_local = -OPEN + 0.035 + 0.05 * i + float(rng.uniform(-0.008, 0.008))
            y_local = sides[i] * (TRAY_HALF_WIDTH + 0.045 + float(rng.uniform(0, 0.01)))
            xy = self.to_world(np.array([x_local, y_local]))
            a = free_body_qpos_address(model, f"item{i}")
            data.qpos[a : a + 3] = (*xy, OBJECT_HALF + 0.0005)
            data.qpos[a + 3 : a + 7] = yaw_quat(phi + float(rng.uniform(-0.3, 0.3)))
            gid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, f"item{i}_geom")
            model.geom_rgba[gid, :3] = colours[int(rng.integers(len(colours)))]
            self._items.append(mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, f"item{i}"))

    # ---- frames --------------------------------------------------------------------------------
    def to_world(self, local: np.ndarray) -> np.ndarray:
        front, phi = self._frame
        c, s = np.cos(phi), np.sin(phi)
        return np.array([front * c + c * local[0] - s * local[1], front * s + s * local[0] + c * local[1]])

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        front, phi = self._frame
        c, s = np.cos(phi), np.sin(phi)
        d = np.asarray(xy)[:2] - np.array([front * c, front * s])
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    def drawer_opening(self, data) -> float:
        return float(-data.qpos[self._slide])  # 0 = closed

    def item_positions(self, data) -> np.ndarray:
        return np.array([data.xpos[b] for b in self._items])

    def items_inside(self, data) -> np.ndarray:
        q = -self.drawer_opening(data)
        out = []
        for p in self.item_positions(data):
            x, y = self.to_local(p)
            x -= q  # into the drawer's own frame
            out.append(0.0 <= x <= TRAY_LENGTH - 0.01 and abs(y) < TRAY_HALF_WIDTH and -0.01 < p[2] < 0.05)
        return np.array(out)

    def score(self, model, data) -> TaskScore:
        inside = self.items_inside(data)
        closed = self.drawer_opening(data) < CLOSED_TOLERANCE
        ok = bool(inside.all() and closed)
        return TaskScore(score=float(ok), success=ok, info={"inside": int(inside.sum()), "closed": bool(closed)})
