"""Run by test_teleop.py in a subprocess: record one episode, start another, then die by SIGKILL."""

from __future__ import annotations

import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from panoptes.data.writer import ShardWriter
from panoptes.robot import get_robot
from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import TeleopConfig
from panoptes_hw.dynamixel import ArmConfig, DynamixelArm, identity_calibration
from panoptes_hw.emulator import ServoChain
from panoptes_hw.teleop import TeleopEvent, TeleopSession


def arm(port: str, name: str, robot, sysfs: str) -> DynamixelArm:
    cfg = ArmConfig(name=name, port=port, sysfs_root=sysfs, approach_velocity=4.0)
    cal = identity_calibration(
        arm=name, model=cfg.model, ticks_per_turn=4096, servo_ids=cfg.ids, joint_names=robot.joint_names
    )
    return DynamixelArm(cfg, robot, cal)


def main(root: Path) -> None:
    robot = get_robot("robopanoptes")
    sysfs = tempfile.mkdtemp()
    with ServoChain() as lc, ServoChain() as fc:
        rig = CameraRig(CameraRigConfig(devices=(CameraConfig(name="head_tip", source="fake", width=32, height=24),)))
        writer = ShardWriter(root, robot=robot, cameras=["head_tip"], source="teleop")
        with rig, arm(lc.port, "leader", robot, sysfs) as leader, arm(fc.port, "follower", robot, sysfs) as follower:
            session = TeleopSession(
                leader=leader,
                follower=follower,
                cameras=rig,
                writer=writer,
                config=TeleopConfig(),
                clock=MonotonicClock(),
            )
            session.prepare()
            threading.Thread(target=session.run, daemon=True).start()
            session.events.put(TeleopEvent.START)
            wait_for(lambda: session.episode_steps >= 5)
            session.events.put(TeleopEvent.STOP)
            wait_for(lambda: session.summary.saved == ["ep000000"])
            session.events.put(TeleopEvent.START)
            wait_for(lambda: session.episode_id == "ep000001" and session.episode_steps >= 3)
            os.kill(os.getpid(), signal.SIGKILL)  # a crash: no finally, no atexit, nothing


def wait_for(condition, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            sys.exit("timed out")  # exit code 1: the test sees it was no crash
        time.sleep(0.02)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
