"""Figures of the twin (a command, not a test): the expert's score through the twin, with the
unchanged teleop stack between the expert leader and the simulated follower, against its score in
``panoptes sim`` on the same seeds; the twin's real-time factor and late ticks at the render size.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass

import numpy as np


@dataclass(kw_only=True)
class TwinFigures:
    task: str
    seeds: list[int]
    twin_scores: list[float]
    sim_scores: list[float]
    real_time_factor: float
    late_ticks: int
    ticks: int
    frames: int
    size: int
    cameras: int
    wall_s: float

    def lines(self) -> list[str]:
        ratio = np.mean(self.twin_scores) / np.mean(self.sim_scores) if np.mean(self.sim_scores) > 0 else float("nan")
        return [
            json.dumps({"figure": "expert score through the twin", "task": self.task, "seeds": self.seeds,
                        "twin": self.twin_scores, "sim": self.sim_scores, "twin_mean": float(np.mean(self.twin_scores)),
                        "sim_mean": float(np.mean(self.sim_scores)), "ratio": float(ratio)}),
            json.dumps({"figure": "twin real-time factor", "size": f"{self.size}x{self.size}", "cameras": self.cameras,
                        "rtf": round(self.real_time_factor, 3), "late_ticks": self.late_ticks, "ticks": self.ticks,
                        "frames": self.frames, "wall_s": round(self.wall_s, 1)}),
        ]  # fmt: skip


def expert_through_twin(task: str, seeds: list[int], size: int = 96, n_cameras: int | None = None) -> TwinFigures:
    from panoptes.data.writer import ShardWriter
    from panoptes.robot import get_robot
    from panoptes.sim.collect import run_expert_episode
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task
    from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
    from panoptes_hw.clock import MonotonicClock
    from panoptes_hw.config import TeleopConfig
    from panoptes_hw.dynamixel import ArmConfig, DynamixelArm, identity_calibration
    from panoptes_hw.teleop import TeleopSession
    from panoptes_hw.twin.twin import SimTwin, TwinConfig

    robot = get_robot("robopanoptes")
    names = list(robot.camera_names)[: n_cameras if n_cameras is not None else None]
    tmp = tempfile.mkdtemp(prefix="panoptes-twin-figures-")
    sysfs = tempfile.mkdtemp()
    cfg = TwinConfig(task=task, seed=seeds[0], episodes=len(seeds), width=size, height=size, cameras=tuple(names),
                     run_dir=f"{tmp}/twin")  # fmt: skip

    def arm(port: str, name: str) -> DynamixelArm:
        c = ArmConfig(name=name, port=port, sysfs_root=sysfs, approach_velocity=2.0)
        cal = identity_calibration(arm=name, model=c.model, ticks_per_turn=4096, servo_ids=c.ids,
                                   joint_names=robot.joint_names)  # fmt: skip
        return DynamixelArm(c, robot, cal)

    t0 = time.monotonic()
    with SimTwin(cfg) as twin:
        cams = tuple(CameraConfig(name=n, source="twin", device=f"{tmp}/twin/cameras.json", width=size, height=size)
                     for n in names)  # fmt: skip
        rig = CameraRig(CameraRigConfig(devices=cams, max_age_s=0.5, ready_timeout_s=120.0))
        writer = ShardWriter(f"{tmp}/demos", robot=robot, cameras=names, source="teleop")
        with rig, arm(f"{tmp}/twin/leader", "leader") as leader, arm(f"{tmp}/twin/follower", "follower") as follower:
            session = TeleopSession(leader=leader, follower=follower, cameras=rig, writer=writer,
                                    config=TeleopConfig(), clock=MonotonicClock())  # fmt: skip
            session.prepare()
            while len(twin.stats.scores) < len(seeds) and twin.error is None:
                session.run(max_ticks=30)
            session.close()
        stats = twin.stats
    if twin.error is not None:
        raise RuntimeError(f"the twin failed: {twin.error}") from twin.error
    sim_scores = []
    with SimRobot(get_task(task), SimConfig(width=16, height=16, cameras=("head_tip",))) as env:
        for seed in seeds:
            sim_scores.append(run_expert_episode(env, seed)[0])
    return TwinFigures(
        task=task, seeds=list(seeds), twin_scores=[s["score"] for s in stats.scores[: len(seeds)]],
        sim_scores=[float(x) for x in sim_scores], real_time_factor=stats.real_time_factor,
        late_ticks=stats.late_ticks, ticks=stats.ticks, frames=stats.frames, size=size, cameras=len(names),
        wall_s=time.monotonic() - t0,
    )  # fmt: skip
