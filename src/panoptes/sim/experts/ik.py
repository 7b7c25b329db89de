"""Damped least-squares inverse kinematics on a scratch copy of the simulator state.

Targets a point on the head (its tip) and, optionally, the direction of the head's axis; the null
space pulls towards a nominal posture so the nine-joint solution is the one a demonstrator would
pick. Used by the experts that push with the head (unbox, stow).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from panoptes.sim.backend import import_mujoco


@dataclass(frozen=True, kw_only=True)
class IKResult:
    q: np.ndarray
    position_error: float  # metres
    axis_error: float  # radians


class HeadIK:
    """IK for the head tip: ``solve(target, axis=None, q0, nominal) -> IKResult``."""

    def __init__(self, model, n_joints: int, head_body: str = "link9", tip_offset: float = 0.024) -> None:
        mj = import_mujoco()
        self._mj = mj
        self.model = model
        self.data = mj.MjData(model)
        self.n = n_joints
        self.body = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, head_body)
        if self.body < 0:
            raise KeyError(f"the scene has no body {head_body!r}")
        self.offset = np.array([0.0, 0.0, tip_offset])  # in the head's frame: along the chain
        self.lower = model.jnt_range[: self.n, 0].copy()
        self.upper = model.jnt_range[: self.n, 1].copy()

    def tip(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        d.qpos[: self.n] = q
        self._mj.mj_kinematics(self.model, d)
        R = d.xmat[self.body].reshape(3, 3)
        return d.xpos[self.body] + R @ self.offset, R[:, 2]

    def solve(
        self,
        target: np.ndarray,
        q0: np.ndarray,
        axis: np.ndarray | None = None,
        nominal: np.ndarray | None = None,
        iterations: int = 120,
        damping: float = 0.02,
        posture_gain: float = 0.05,
    ) -> IKResult:
        mj, m, d = self._mj, self.model, self.data
        q = np.clip(np.asarray(q0, dtype=float).copy(), self.lower, self.upper)
        nominal = q.copy() if nominal is None else np.asarray(nominal, dtype=float)
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        target = np.asarray(target, dtype=float)
        for _ in range(iterations):
            p, z = self.tip(q)
            mj.mj_comPos(m, d)
            mj.mj_jac(m, d, jacp, jacr, p, self.body)
            err = [target - p]
            rows = [jacp[:, : self.n]]
            if axis is not None:
                # Rotational error that turns the head axis z onto the wanted axis (two useful rows).
                err.append(0.3 * np.cross(z, axis))
                rows.append(0.3 * jacr[:, : self.n])
            e = np.concatenate(err)
            J = np.concatenate(rows)
            JJt = J @ J.T + damping**2 * np.eye(len(e))
            dq = J.T @ np.linalg.solve(JJt, e)
            pinv = J.T @ np.linalg.solve(JJt, np.eye(len(e)))
            dq += (np.eye(self.n) - pinv @ J) @ (posture_gain * (nominal - q))
            step = np.linalg.norm(dq)
            if step > 0.25:
                dq *= 0.25 / step
            q = np.clip(q + dq, self.lower, self.upper)
        p, z = self.tip(q)
        axis_err = 0.0 if axis is None else float(np.arccos(np.clip(z @ axis, -1, 1)))
        return IKResult(q=q, position_error=float(np.linalg.norm(target - p)), axis_error=axis_err)


def arch_seeds(heading: float, n_joints: int = 9) -> list[np.ndarray]:
    """Starting postures for a head-down target at ``heading``: the body rises from the table and
    arches over, in a few shapes."""
    from panoptes.sim.experts.flat import flat_pose, side_for

    seeds = []
    sides = (side_for(heading),)
    if min(abs(np.sin(heading)), 1.0) < 0.4:  # near the x axis both sides reach: try both
        sides = (1, -1)
    for side, lift in ((s, lv) for s in sides for lv in LIFTS):
        for curl in ((0, 0, 0), (0.2, -0.2, 0.0)):
            seeds.append(flat_pose(side, heading, curl, lift, n_joints))
    return seeds


LIFTS = ((1.2, -0.5, -0.6, -0.6), (0.9, -0.2, -0.6, -0.8), (0.6, 0.0, -0.4, -0.9), (1.4, -0.9, -0.6, -0.3))


def solve_head_down(ik: HeadIK, target: np.ndarray, q_prev: np.ndarray | None = None) -> IKResult:
    """Best of several starts (and the previous solution, which keeps paths continuous)."""
    heading = float(np.arctan2(target[1] - 0.0, target[0]))
    down = np.array([0.0, 0.0, -1.0])
    if q_prev is not None:  # along a path the previous solution is almost always the right start
        res = ik.solve(target, q0=q_prev, axis=down, nominal=q_prev, iterations=60)
        if res.position_error < 0.003 and res.axis_error < 0.1 and _below_table(ik, res.q) == 0:
            return res
    starts = ([q_prev] if q_prev is not None else []) + arch_seeds(heading, ik.n)
    best = None
    for q0 in starts:
        res = ik.solve(target, q0=q0, axis=down, nominal=q0, iterations=80)
        cost = res.position_error + 0.02 * res.axis_error + _below_table(ik, res.q)
        if q_prev is not None:
            cost += 0.002 * float(np.abs(res.q - q_prev).sum())
        if best is None or cost < best[0]:
            best = (cost, res)
    return best[1]


def _below_table(ik: HeadIK, q: np.ndarray) -> float:
    ik.tip(q)
    z = ik.data.xpos[1 : ik.n + 2, 2]
    return float(np.clip(0.02 - z, 0, None).sum() * 5)
