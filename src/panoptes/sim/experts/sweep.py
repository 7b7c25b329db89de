"""The sweeping expert: whole-body spiral sweeps that end in a scoop.

The body lies flat on the table, curved so that its tip leads (a "leading spiral"), and turns about
joint1. A leading spiral's surface faces inwards, so the blocks it meets slide along it towards the
base, under the shelf as well as in the open, and gather in front of its inner part. At the end of the
turn the body lies along the x axis and curls up completely: the curl closes around the gathered
blocks and leaves them in the half of the zone next to it; the body then uncurls while it lifts. Two half-turns cover the table; then the
expert reads the block positions (privileged state) and runs short sector sweeps for the ones left
outside. Timing, curvature and landing headings are randomised.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from panoptes.sim.experts.base import ScriptedExpert, Segment
from panoptes.sim.experts.flat import flat_pose

PI = np.pi
SCOOP_CURL = 1.5  # rad at joints 3, 5, 7: the body closes into a ring beside the base
LAND_CURL = 1.0  # near the shelf, land curled so the body touches down inside its inner edge
SPIRAL_PROFILE = (1.0, 1.0, 1.0)  # curl of joints 3, 5, 7 relative to the sampled curvature
REACH = 0.39  # metres from the base: blocks pushed further out are given up


def rest_pose(n_joints: int = 9) -> np.ndarray:
    """Where a demonstration ends: upright with the head bowed. It differs from the start (straight up),
    so a policy can tell "done" from "not started" by its joints alone."""
    q = np.zeros(n_joints)
    q[n_joints - 1] = 0.8
    q[n_joints - 3] = 0.4
    return q


class SweepExpert(ScriptedExpert):
    def __init__(self, task, rng: np.random.Generator, speed: float = 1.25, max_recoveries: int = 3) -> None:
        super().__init__(task, rng, speed)
        self.max_recoveries = max_recoveries

    def script(self, model, data) -> Iterator[Segment]:
        rng = self.rng
        # The two half-turns: over +y counter-clockwise ending at -x, then over -y ending at +x.
        # A half with nothing left to bring in is skipped (it could only disturb the zone).
        if self.outside_between(model, data, 0.0, PI):
            yield from self.sector(1, float(rng.uniform(0.0, 0.15)), PI, +1)
        if self.outside_between(model, data, PI, 2 * PI):
            yield from self.sector(-1, PI + float(rng.uniform(0.25, 0.45)), 2 * PI, +1)
        tried: list[tuple[int, float, float, int]] = []
        for _ in range(self.max_recoveries):
            plan = self.recovery_plan(model, data, tried)
            if plan is None:
                break
            tried.append(plan)
            yield from self.sector(*plan)
        yield Segment(rest_pose(len(self._q)), self.jitter(1.0), "rest")

    # ---- primitives ----------------------------------------------------------------------------
    def sector(self, side: int, start: float, end: float, direction: int) -> Iterator[Segment]:
        """Land at heading ``start``, turn a leading spiral to ``end`` (0 or pi), scoop, rise."""
        rng = self.rng
        b = direction * float(rng.uniform(0.3, 0.42))
        spiral = tuple(b * f for f in SPIRAL_PROFILE)
        omega = float(rng.uniform(0.7, 0.9))  # rad/s of the turn
        land = direction * LAND_CURL if self._shelf_near(start) else 0.0
        pre = flat_pose(side, start)
        pre[0] = 0.0
        pre[2] = side * 0.6  # bend up, so the body comes down from above
        yield Segment(pre, self.jitter(0.8), "approach")
        yield Segment(flat_pose(side, start, (land, land, land), (0.4, 0, 0, 0)), self.jitter(0.6), "land")
        yield Segment(flat_pose(side, start, (land, land, land)), self.jitter(0.4), "land")
        yield Segment(flat_pose(side, start, spiral), self.jitter(0.8), "open")
        yield Segment(flat_pose(side, end, spiral), abs(end - start) / omega, "turn")
        c = direction * SCOOP_CURL
        for k in range(3):  # close from the base outwards, so the ring wraps the gathered blocks
            curl = tuple(c if i <= k else spiral[i] for i in range(3))
            yield Segment(flat_pose(side, end, curl), self.jitter(0.8), "scoop")
        # Uncurl while lifting: the body leaves the gathered blocks from above, and it never passes back
        # through the pose it had before the scoop (same joints, other phase). A policy that sees only
        # the last 0.2 s could not tell "scooped already" from "about to scoop" there (measured: a
        # policy trained on uncurl-then-lift demos skipped the scoop and lifted).
        yield Segment(flat_pose(side, end, lift=(1.5, 0, 0, 0)), self.jitter(1.4), "lift")
        up = np.zeros_like(pre)
        up[1] = flat_pose(side, end)[1]
        up[2] = side * 1.5
        yield Segment(up, self.jitter(0.8), "rise")

    def outside_angles(self, model, data) -> np.ndarray:
        """Headings (0..2 pi) of the objects still outside the zone and within reach."""
        task = self.task
        pos = task.object_positions(data)[~task.in_zone(model, data)]
        pos = pos[(pos[:, 2] > -0.05) & (np.hypot(pos[:, 0], pos[:, 1]) < REACH)]
        return np.arctan2(pos[:, 1], pos[:, 0]) % (2 * PI)

    def outside_between(self, model, data, lo: float, hi: float) -> int:
        a = self.outside_angles(model, data)
        return int(np.sum((a >= lo - 0.1) & (a <= hi + 0.1)))

    def _shelf_near(self, heading: float) -> bool:
        """Whether a straight body landing at ``heading`` would come down on the shelf."""
        opts = self.task.options
        if not opts.shelf:
            return False
        return abs(np.angle(np.exp(1j * (heading - self.task.shelf_yaw)))) < 0.65

    def recovery_plan(self, model, data, tried=()) -> tuple[int, float, float, int] | None:
        """A sector sweep through the largest group of objects still outside the zone (and within
        reach); a sweep already tried costs more, so a second try goes about it another way."""
        angles = self.outside_angles(model, data)
        if len(angles) == 0:
            return None
        # Four ways to end a sweep in a scoop: (side, end heading, direction).
        best = None
        for a in angles:
            for side, end, direction in ((1, PI, 1), (1, 0.0, -1), (-1, 2 * PI, 1), (-1, PI, -1)):
                lo, hi = (0.0, PI) if side == 1 else (PI, 2 * PI)
                if not lo - 0.05 <= a <= hi + 0.05:
                    continue
                start = float(np.clip(a - direction * 0.45, lo, hi))
                if direction * (end - start) <= 0.2:
                    continue
                covered = int(
                    np.sum((np.minimum(start, end) - 0.05 <= angles) & (angles <= np.maximum(start, end) + 0.05))
                )
                cost = abs(end - start) - 0.8 * covered
                if any(t[0] == side and t[3] == direction and abs(t[1] - start) < 0.3 for t in tried):
                    cost += 2.0
                if best is None or cost < best[0]:
                    best = (cost, side, start, end if end != 0.0 else 0.0, direction)
        if best is None:
            return None
        _, side, start, end, direction = best
        return side, start, end, direction
