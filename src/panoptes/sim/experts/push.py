"""Pushing with the head: the body arches over and the head comes down vertically, like a finger,
then moves along a straight line at a fixed height. Used by the unboxing and stowing experts."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from panoptes.sim.experts.base import ScriptedExpert, Segment
from panoptes.sim.experts.ik import HeadIK, solve_head_down


class HeadPushExpert(ScriptedExpert):
    """Adds ``move_head`` (a straight head-down path) and ``go_home`` to a scripted expert."""

    push_speed = 0.10  # m/s along a push
    waypoint_step = 0.015  # metres between IK solutions along a path

    def reset(self, model, data, start: np.ndarray) -> None:
        self.ik = HeadIK(model, len(start))
        self._q_plan = np.asarray(start, dtype=float).copy()
        super().reset(model, data, start)

    def move_head(self, points: list[np.ndarray], label: str, speed: float | None = None) -> Iterator[Segment]:
        """Head tip through ``points`` (straight lines between them), head pointing down."""
        speed = speed or self.push_speed
        current = self.ik.tip(self._q_plan)[0]
        for p in points:
            p = np.asarray(p, dtype=float)
            n = max(1, int(np.ceil(np.linalg.norm(p - current) / self.waypoint_step)))
            for k in range(1, n + 1):
                target = current + (p - current) * k / n
                q = solve_head_down(self.ik, target, self._q_plan).q
                step = float(np.linalg.norm(p - current) / n)
                # Joint-space speed also bounds the time: big posture changes are not rushed.
                seconds = max(step / speed, float(np.abs(q - self._q_plan).max()) / 1.2, 0.05)
                self._q_plan = q
                yield Segment(q, self.jitter(seconds, 0.1), label)
            current = p

    def reach(self, point: np.ndarray, label: str, seconds: float = 1.5) -> Iterator[Segment]:
        """Go to a head-down pose above ``point`` in one joint-space move (no straight line)."""
        q = solve_head_down(self.ik, np.asarray(point, dtype=float), None).q
        dist = float(np.abs(q - self._q_plan).max())
        self._q_plan = q
        yield Segment(q, self.jitter(max(seconds, dist / 1.2)), label)

    def go_home(self) -> Iterator[Segment]:
        lift = self._q_plan.copy()
        lift[0] *= 0.6
        self._q_plan = lift
        yield Segment(lift, self.jitter(0.8), "retreat")
        self._q_plan = np.zeros_like(lift)
        yield Segment(self._q_plan, self.jitter(1.5), "home")
