"""The stowing expert: push each object sideways onto the open drawer's floor with the head, then
push the drawer's front closed. Objects that are not inside yet get pushed again before closing."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from panoptes.sim.experts.base import Segment
from panoptes.sim.experts.push import HeadPushExpert
from panoptes.sim.tasks.stow import OBJECT_HALF, TRAY_HALF_WIDTH


class StowExpert(HeadPushExpert):
    max_rounds = 2

    def script(self, model, data) -> Iterator[Segment]:
        task = self.task
        z = OBJECT_HALF + 0.006
        for _ in range(self.max_rounds):
            inside = task.items_inside(data)
            if inside.all():
                break
            for k in np.flatnonzero(~inside):
                p = task.item_positions(data)[k]
                local = task.to_local(p)
                side = np.sign(local[1]) or 1.0
                opening = task.drawer_opening(data)
                x_in = float(np.clip(local[0], -opening + 0.03, -0.02))  # stay on the exposed floor
                start = task.to_world(np.array([local[0], local[1] + side * 0.045]))
                end = task.to_world(np.array([x_in, float(self.rng.uniform(-0.015, 0.015)) + side * 0.02]))
                yield from self.reach(np.array([*start, z + 0.06]), "approach")
                yield from self.move_head([np.array([*start, z])], "descend", speed=0.08)
                yield from self.move_head([np.array([*end, z])], "push")
                yield from self.move_head([np.array([*end, z + 0.07])], "raise", speed=0.12)
        # Close: from in front of the panel, push it along the drawer's axis.
        opening = task.drawer_opening(data)
        zc = 0.035
        start = task.to_world(np.array([-opening - 0.045, float(self.rng.uniform(-0.2, 0.2)) * TRAY_HALF_WIDTH]))
        end = task.to_world(np.array([0.02, 0.0]))
        yield from self.reach(np.array([*start, zc + 0.06]), "approach")
        yield from self.move_head([np.array([*start, zc])], "descend", speed=0.08)
        yield from self.move_head([np.array([*end, zc])], "close")
        yield from self.move_head([np.array([*end, zc + 0.08])], "raise", speed=0.12)
        yield from self.go_home()
