"""Where each camera's tile sits in the mosaic, derived from the robot description.

The body cameras are laid out by where they ride on the body: the head's cameras first, as a ring
around the one that looks along the chain (placed by the direction each looks at the home pose, in
the top-down camera's picture orientation: +x to the right, +y up), then one column per link from
the head down to the base. External cameras (the top-down view) get their own panel on the left.
Nothing here knows how many cameras or links a robot has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from panoptes.robot.description import Camera, RobotDescription

LABEL_H = 12  # pixels of the label bar above each tile
GAP = 4


@dataclass(frozen=True, kw_only=True)
class Tile:
    camera: str
    label: str
    x: int  # top-left corner of the image (the label bar sits above it)
    y: int
    size: int


@dataclass(frozen=True, kw_only=True)
class MosaicLayout:
    width: int
    height: int
    tiles: tuple[Tile, ...]
    header: tuple[int, int, int, int]  # x, y, w, h of the title bar
    strip: tuple[int, int, int, int]  # x, y, w, h of the joint strip
    groups: tuple[tuple[str, tuple[str, ...]], ...]  # (group label, camera names) in layout order

    def tile(self, camera: str) -> Tile:
        for t in self.tiles:
            if t.camera == camera:
                return t
        raise KeyError(f"the mosaic has no tile for camera {camera!r}; it has {[t.camera for t in self.tiles]}")


def body_groups(robot: RobotDescription) -> list[tuple[int, list[Camera]]]:
    """The body cameras grouped by the link they ride on, from the head (last link) to the base."""
    by_link: dict[int, list[Camera]] = {}
    for c in robot.body_cameras:
        by_link.setdefault(c.link, []).append(c)
    return [(link, by_link[link]) for link in sorted(by_link, reverse=True)]


def ring_cells(cameras: list[Camera]) -> dict[str, tuple[int, int]]:
    """(row, col) in a 3x3 grid: the camera looking most nearly along the chain (+z at home) in the
    centre, the others around it by the horizontal direction they look in."""
    axes = {c.name: c.optical_axis for c in cameras}
    centre = max(cameras, key=lambda c: axes[c.name][2]).name
    cells = {centre: (1, 1)}
    free = [(r, k) for r in range(3) for k in range(3) if (r, k) != (1, 1)]
    for c in cameras:
        if c.name == centre:
            continue
        d = axes[c.name][:2]
        d = d / (np.linalg.norm(d) or 1.0)
        want = (1 - int(round(d[1])), 1 + int(round(d[0])))  # image row grows downwards: +y is up
        cell = want if want in free else min(free, key=lambda rc: (rc[0] - want[0]) ** 2 + (rc[1] - want[1]) ** 2)
        free.remove(cell)
        cells[c.name] = cell
    return cells


def short_label(camera: Camera) -> str:
    return camera.name.replace("_side", " s").replace("head_", "").replace("link", "L")


def mosaic_layout(robot: RobotDescription, tile: int = 64, panel: int | None = None, strip_h: int = 90) -> MosaicLayout:
    """The layout for ``robot``: a header, the external-camera panel(s), the head ring, one column per
    link (head to base), and the joint strip along the bottom."""
    groups = body_groups(robot)
    if not groups:
        raise ValueError(f"robot {robot.name!r} has no body cameras to lay out")
    cell = tile + LABEL_H + GAP
    header_h = 20
    top = header_h + GAP
    tiles: list[Tile] = []
    layout_groups: list[tuple[str, tuple[str, ...]]] = []
    x = GAP
    panel = panel or 3 * cell - LABEL_H - GAP
    for ext in robot.external_cameras:
        tiles.append(Tile(camera=ext.name, label=ext.name, x=x, y=top + LABEL_H, size=panel))
        layout_groups.append((ext.name, (ext.name,)))
        x += panel + GAP
    head_link, head = groups[0]
    ring = len(head) <= 9  # a 3x3 grid holds the head's ring; a bigger head gets a column like a link
    if ring:
        cells = ring_cells(head)
        for c in head:
            r, k = cells[c.name]
            tiles.append(
                Tile(camera=c.name, label=short_label(c), x=x + k * cell, y=top + LABEL_H + r * cell, size=tile)
            )
        layout_groups.append((f"head (link {head_link})", tuple(c.name for c in head)))
        x += 3 * cell
    rows = 0
    for link, cams in groups[1:] if ring else groups:
        for i, c in enumerate(sorted(cams, key=lambda c: c.name)):
            tiles.append(Tile(camera=c.name, label=short_label(c), x=x, y=top + LABEL_H + i * cell, size=tile))
        rows = max(rows, len(cams))
        layout_groups.append((f"link {link}", tuple(c.name for c in cams)))
        x += cell
    body_h = max(panel + LABEL_H if robot.external_cameras else 0, 3 * cell if ring else 0, rows * cell)
    width = x + GAP
    strip_y = top + body_h + GAP
    height = strip_y + strip_h + GAP
    width += width % 2  # H.264 with 4:2:0 chroma wants even sides
    height += height % 2
    return MosaicLayout(
        width=width,
        height=height,
        tiles=tuple(tiles),
        header=(0, 0, width, header_h),
        strip=(GAP, strip_y, width - 2 * GAP, strip_h),
        groups=tuple(layout_groups),
    )
