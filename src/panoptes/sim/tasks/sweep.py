"""Sweeping (paper: 24 blocks, or large objects, into the 20x20 cm zone around the base).

Blocks start in a ring around the robot, a few of them under a low shelf that only a body lying
flat on the table can reach. The score is the paper's: the fraction of objects whose centre is in
the zone; a large object counts only if it is also still upright (tilt under 30 degrees).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from panoptes.sim.scene import SceneBuilder
from panoptes.sim.tasks.base import (
    ShapeSet,
    SimTask,
    TaskOptions,
    TaskScore,
    free_body_qpos_address,
    palette_colours,
    upright_cos,
    yaw_quat,
)

UPRIGHT_COS = float(np.cos(np.deg2rad(30)))
SHELF_HEIGHT = 0.062  # underside of the shelf board: the flat arm (top at 0.045 m) passes, a raised one cannot
SHELF_DEPTH = 0.17  # radial
SHELF_WIDTH = 0.20  # tangential
SHELF_OUTER = 0.45  # radius of the back panel, just beyond the arm's reach


@dataclass(frozen=True, kw_only=True)
class SweepOptions(TaskOptions):
    episode_seconds: float = 40.0
    n_blocks: int = 24
    n_large: int = 0
    shelf: bool = True
    n_under_shelf: int = 4
    block_size: float = 0.025  # cube side, metres ("small blocks")
    large_size: tuple[float, float, float] = (0.06, 0.06, 0.09)
    ring: tuple[float, float] = (0.16, 0.34)  # radii the blocks start between
    zone_half: float = 0.10  # the zone is |x|, |y| < zone_half around the base
    success_fraction: float = 0.9  # an episode "succeeds" when at least this fraction is in the zone

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "ring", tuple(float(r) for r in self.ring))
        object.__setattr__(self, "large_size", tuple(float(s) for s in self.large_size))
        if self.n_blocks < 0 or self.n_large < 0 or self.n_blocks + self.n_large == 0:
            raise ValueError(f"a sweep needs objects: n_blocks={self.n_blocks}, n_large={self.n_large}")
        if not (self.zone_half * np.sqrt(2) < self.ring[0] < self.ring[1] <= 0.4):
            raise ValueError(
                f"ring must satisfy zone corner {self.zone_half * np.sqrt(2):.3f} < r0 < r1 <= 0.4, got {self.ring}"
            )
        if self.shelf and self.n_under_shelf > self.n_blocks:
            raise ValueError(f"n_under_shelf ({self.n_under_shelf}) exceeds n_blocks ({self.n_blocks})")


class SweepTask(SimTask):
    name = "sweep"
    paper_row = "Sweeping"
    options_type = SweepOptions
    options: SweepOptions

    def __init__(self, options: SweepOptions | None = None) -> None:
        super().__init__(options)
        self.objects: list[str] = []
        self.large: list[str] = []

    # ---- scene -----------------------------------------------------------------------------------
    def build(self, scene: SceneBuilder) -> None:
        o = self.options
        h = o.block_size / 2
        for i in range(o.n_blocks):
            name = f"block{i}"
            body = scene.body(name, pos=(0.5 + 0.05 * i, 0, h))
            body.append(_free())
            shape = _block_shape(i, o.shapes, h)
            body.append(_geom(f"{name}_geom", shape, mass=0.018, friction=0.4))
            self.objects.append(name)
        lx, ly, lz = (s / 2 for s in o.large_size)
        for i in range(o.n_large):
            name = f"large{i}"
            body = scene.body(name, pos=(-0.5 - 0.1 * i, 0, lz))
            body.append(_free())
            shape = ("cylinder", (max(lx, ly), lz)) if o.shapes is ShapeSet.UNSEEN else ("box", (lx, ly, lz))
            body.append(_geom(f"{name}_geom", shape, mass=0.06, friction=0.4))
            self.objects.append(name)
            self.large.append(name)
        if o.shelf:
            _add_shelf(scene)

    # ---- episodes --------------------------------------------------------------------------------
    def reset(self, model, data, rng: np.random.Generator) -> None:
        from panoptes.sim.backend import import_mujoco

        mj = import_mujoco()
        o = self.options
        shelf_yaw = float(rng.uniform(-np.pi, np.pi))
        if o.shelf:
            sid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, "shelf")
            model.body_quat[sid] = yaw_quat(shelf_yaw)
        taken: list[tuple[float, float, float]] = []  # (x, y, radius)
        colours = palette_colours(o.palette)
        for i, name in enumerate(self.objects):
            large = name in self.large
            radius = (max(o.large_size[:2]) * 0.75 + 0.02) if large else o.block_size * 0.8
            if not large and o.shelf and i < o.n_under_shelf:
                xy = _sample_under_shelf(rng, shelf_yaw, taken, radius)
            else:
                r0, r1 = (o.ring[0] + 0.02, min(o.ring[1], 0.28)) if large else o.ring
                xy = _sample_ring(rng, r0, r1, taken, radius, avoid_yaw=shelf_yaw if o.shelf else None)
            taken.append((xy[0], xy[1], radius))
            adr = free_body_qpos_address(model, name)
            z = (o.large_size[2] if large else o.block_size) / 2 + 0.0005
            data.qpos[adr : adr + 3] = (xy[0], xy[1], z)
            data.qpos[adr + 3 : adr + 7] = yaw_quat(float(rng.uniform(0, np.pi)))
            gid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, f"{name}_geom")
            model.geom_rgba[gid, :3] = colours[int(rng.integers(len(colours)))]
        self._ids = [mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, n) for n in self.objects]
        self.shelf_yaw = shelf_yaw

    def object_positions(self, data) -> np.ndarray:
        return np.array([data.xpos[b] for b in self._ids])

    def in_zone(self, model, data) -> np.ndarray:
        o = self.options
        p = self.object_positions(data)
        inside = (np.abs(p[:, 0]) < o.zone_half) & (np.abs(p[:, 1]) < o.zone_half) & (p[:, 2] > -0.05)
        for k, name in enumerate(self.objects):
            if name in self.large:
                inside[k] &= upright_cos(data, self._ids[k]) > UPRIGHT_COS
        return inside

    def score(self, model, data) -> TaskScore:
        inside = self.in_zone(model, data)
        frac = float(inside.mean())
        return TaskScore(
            score=frac,
            success=frac >= self.options.success_fraction,
            info={"in_zone": int(inside.sum()), "n_objects": len(inside)},
        )


# ---- geometry helpers --------------------------------------------------------------------------------


def _free():
    import xml.etree.ElementTree as ET

    return ET.Element("freejoint")


def _geom(name: str, shape: tuple[str, tuple[float, ...]], mass: float, friction: float):
    import xml.etree.ElementTree as ET

    from panoptes.sim.mjcf import fmt

    kind, size = shape
    return ET.Element(
        "geom", name=name, type=kind, size=fmt(size), mass=f"{mass:g}", friction=f"{friction:g} 0.005 0.0001",
        rgba="0.8 0.2 0.1 1", condim="4",
    )  # fmt: skip


def _block_shape(i: int, shapes: ShapeSet, h: float) -> tuple[str, tuple[float, ...]]:
    if shapes is ShapeSet.TRAIN:
        return "box", (h, h, h)
    # Unseen shapes: alternate cylinders and flat bars, never seen in training.
    return ("cylinder", (h, h)) if i % 2 == 0 else ("box", (1.5 * h, 0.6 * h, h))


def _add_shelf(scene: SceneBuilder) -> None:
    """A low shelf: a board on a back panel beyond the arm's reach, open on the other three sides."""
    import xml.etree.ElementTree as ET

    from panoptes.sim.mjcf import fmt

    scene.material("shelf_wood", (0.45, 0.32, 0.22, 1))
    body = scene.body("shelf", pos=(0, 0, 0))
    board_t = 0.008
    r_mid = SHELF_OUTER - SHELF_DEPTH / 2
    ET.SubElement(body, "geom", name="shelf_board", type="box", material="shelf_wood",
                  size=fmt([SHELF_DEPTH / 2, SHELF_WIDTH / 2, board_t / 2]),
                  pos=fmt([r_mid, 0, SHELF_HEIGHT + board_t / 2]))  # fmt: skip
    ET.SubElement(body, "geom", name="shelf_back", type="box", material="shelf_wood",
                  size=fmt([0.005, SHELF_WIDTH / 2, (SHELF_HEIGHT + board_t) / 2]),
                  pos=fmt([SHELF_OUTER + 0.005, 0, (SHELF_HEIGHT + board_t) / 2]))  # fmt: skip


def _to_world(yaw: float, r: float, t: float) -> np.ndarray:
    """Shelf frame (radial r, tangential t) -> world xy; the shelf body is at the origin, rotated by yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * r - s * t, s * r + c * t])


def _sample_under_shelf(rng, yaw: float, taken, radius: float) -> np.ndarray:
    for _ in range(500):
        r = rng.uniform(SHELF_OUTER - SHELF_DEPTH + 0.02, 0.37)
        t = rng.uniform(-SHELF_WIDTH / 2 + 0.025, SHELF_WIDTH / 2 - 0.025)
        xy = _to_world(yaw, r, t)
        if all(np.hypot(*(xy - (x, y))) > radius + rr for x, y, rr in taken):
            return xy
    raise RuntimeError("could not place a block under the shelf; use fewer n_under_shelf")


def _sample_ring(rng, r0: float, r1: float, taken, radius: float, avoid_yaw: float | None) -> np.ndarray:
    for _ in range(2000):
        r = np.sqrt(rng.uniform(r0**2, r1**2))  # uniform over the annulus' area
        a = rng.uniform(-np.pi, np.pi)
        xy = np.array([r * np.cos(a), r * np.sin(a)])
        if avoid_yaw is not None:  # keep the shelf's own footprint for the blocks placed under it
            local = _to_world(-avoid_yaw, *xy)
            if local[0] > SHELF_OUTER - SHELF_DEPTH - radius and abs(local[1]) < SHELF_WIDTH / 2 + radius:
                continue
        if all(np.hypot(*(xy - (x, y))) > radius + rr for x, y, rr in taken):
            return xy
    raise RuntimeError(f"could not place all objects in the ring {r0:.2f}-{r1:.2f} m; use fewer objects")
