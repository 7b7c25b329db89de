"""Run by test_signals.py in a subprocess: the teleop loop (leader, follower, recording) against two
emulated chains the test owns, interrupted by the test's signals over and over in one process.

Protocol on stdin/stdout, one line each:
  test -> ``go any``      connect both arms, start the loop and a recording, print ``READY``;
                          the test then signals at a moment of its choosing
  test -> ``go write K``  the same, and this process signals itself (the signal the test named
                          with ``sig N``) while the K-th sync write is half written on the wire
  test -> ``sig N``       the signal for ``go write``
  this -> ``DONE exc=<exception> inside=<transaction in progress when the signal arrived>``
          after the arms are closed (the torque-off path has run)
  test -> ``quit``

argv: leader port, follower port, mode: ``held`` (the CLI's handler, panoptes_hw.interrupts) or
``raw`` (a handler that raises at once, as a library user without the CLI would have).
"""

from __future__ import annotations

import os
import signal
import sys
import tempfile
from pathlib import Path

import numpy as np

from panoptes.data.writer import ShardWriter
from panoptes.interfaces import Frame
from panoptes.robot import get_robot
from panoptes_hw import interrupts
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import TeleopConfig
from panoptes_hw.dynamixel import ArmConfig, DynamixelArm, TorqueOffError, identity_calibration
from panoptes_hw.teleop import TeleopEvent, TeleopSession

SYNC_WRITE = 0x83


class OneCamera:
    camera_names = ["head_tip"]

    def __init__(self) -> None:
        self.image = np.zeros((8, 8, 3), np.uint8)

    def latest_frames(self) -> list[Frame]:
        import time

        return [Frame(camera="head_tip", timestamp=time.monotonic(), image=self.image)]


class SyncWriteTrap:
    """Wraps the SDK port's writePort: the armed sync write is written in two halves, and the
    signal is sent to this process between them."""

    def __init__(self) -> None:
        self.countdown = 0
        self.signum = 0

    def wrap(self, port) -> None:
        write = port.writePort

        def write_port(packet):
            if self.countdown and len(packet) > 7 and packet[7] == SYNC_WRITE:
                self.countdown -= 1
                if self.countdown == 0:
                    half = len(packet) // 2
                    n = write(packet[:half])
                    os.kill(os.getpid(), self.signum)
                    return n + write(packet[half:])
            return write(packet)

        port.writePort = write_port


def make_arm(port: str, name: str, robot, sysfs: str) -> DynamixelArm:
    cfg = ArmConfig(name=name, port=port, sysfs_root=sysfs, approach_velocity=6.0, retries=1)
    cal = identity_calibration(
        arm=name, model=cfg.model, ticks_per_turn=4096, servo_ids=cfg.ids, joint_names=robot.joint_names
    )
    return DynamixelArm(cfg, robot, cal)


def raw_handler(signum, frame):
    raise KeyboardInterrupt(signum)


def main(leader_port: str, follower_port: str, mode: str) -> None:
    if mode == "held":
        interrupts.install()
    else:
        signal.signal(signal.SIGINT, raw_handler)
        signal.signal(signal.SIGTERM, raw_handler)
    robot = get_robot("robopanoptes")
    sysfs = tempfile.mkdtemp()
    root = Path(tempfile.mkdtemp())
    trap = SyncWriteTrap()
    cameras = OneCamera()
    for line in sys.stdin:
        words = line.split()
        if words[0] == "quit":
            return
        if words[0] == "sig":
            trap.signum = int(words[1])
            continue
        trap.countdown = 0
        armed = int(words[2]) if words[1] == "write" else 0
        interrupts.landing.inside = "(no signal)"
        writer = ShardWriter(root / f"run{interrupts.landing.count}", robot=robot, cameras=["head_tip"])
        session = None
        outcome = "none"
        try:
            with (
                make_arm(leader_port, "leader", robot, sysfs) as leader,
                make_arm(follower_port, "follower", robot, sysfs) as follower,
            ):
                trap.wrap(follower.bus._port)
                session = TeleopSession(
                    leader=leader, follower=follower, cameras=cameras, writer=writer, config=TeleopConfig(),
                    clock=MonotonicClock(),
                )  # fmt: skip
                session.prepare()
                session.events.put(TeleopEvent.START)
                print("READY", flush=True)
                trap.countdown = armed  # the K-th sync write of the loop from here
                session.run()
        except TorqueOffError as e:
            outcome = f"TorqueOffError:{list(e.servo_ids)}"
        except KeyboardInterrupt as e:
            outcome = type(e).__name__ + (f":{e.signum}" if isinstance(e, interrupts.Interrupted) else "")
        finally:
            if session is not None:
                session.close()
        inside = interrupts.landing.inside if mode == "held" else "(not tracked)"
        print(f"DONE exc={outcome} inside={inside.replace(' ', '_') or 'nothing'}", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:4])
