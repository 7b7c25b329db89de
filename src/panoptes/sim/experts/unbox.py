"""The unboxing expert: arch over the box, bring the head down beside the lid's handle, and push the
lid off sideways. If the lid is still on (it slipped past the head), push again from the other side."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from panoptes.sim.experts.base import Segment
from panoptes.sim.experts.push import HeadPushExpert
from panoptes.sim.tasks.unbox import BOX_HEIGHT, LID_T


class UnboxExpert(HeadPushExpert):
    max_attempts = 3

    def script(self, model, data) -> Iterator[Segment]:
        task = self.task
        direction = 1.0 if self.rng.random() < 0.5 else -1.0
        for _ in range(self.max_attempts):
            lid = task.lid_position(data)
            r = np.hypot(lid[0], lid[1])
            radial = lid[:2] / max(r, 1e-6)
            tangent = direction * np.array([-radial[1], radial[0]])
            z_push = BOX_HEIGHT + LID_T + 0.008  # the head's side meets the handle just above the lid
            offset = float(self.rng.uniform(-0.01, 0.01))
            start = lid[:2] - 0.10 * tangent + offset * radial
            end = lid[:2] + float(self.rng.uniform(0.12, 0.15)) * tangent + offset * radial
            yield from self.reach(np.array([*start, z_push + 0.05]), "approach")
            yield from self.move_head([np.array([*start, z_push])], "descend", speed=0.08)
            yield from self.move_head([np.array([*end, z_push])], "push")
            yield from self.move_head([np.array([*end, z_push + 0.06])], "raise", speed=0.1)
            if task.lid_off(data):
                break
            direction = -direction  # the lid slid past: push back from the other side
        yield from self.go_home()
