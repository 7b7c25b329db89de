"""A rollout through `panoptes serve` on the simulated twin, with the policy server killed mid-rollout."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from panoptes.errors import PolicyUnavailable
from panoptes.robot import get_robot
from panoptes_hw.cameras import CameraConfig, CameraRigConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import HardwareConfig, RolloutConfig
from panoptes_hw.dynamixel import Reg
from panoptes_hw.robot import PanoptesRobot
from panoptes_hw.rollout import run_rollout
from panoptes_hw.twin import SimTwin, TwinConfig
from serve_fixtures import NECK, TOKEN, serve_process, tiny_checkpoint

from .conftest import make_arm
from .test_teleop import wait_for

CALIBRATION = Path(__file__).resolve().parents[2] / "hardware_drivers" / "configs" / "calibration"


class TappedRobot(PanoptesRobot):
    """The real robot, noting the joints it reads and the targets it is sent (in order)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.trace: list[tuple[str, np.ndarray]] = []

    def read_joints(self):
        state = super().read_joints()
        self.trace.append(("read", np.asarray(state.position, dtype=float).copy()))
        return state

    def command_joints(self, target: np.ndarray) -> None:
        super().command_joints(target)
        self.trace.append(("command", np.asarray(target, dtype=float).copy()))


def twin_rollout_config(path: Path, run: Path) -> Path:
    """configs/twin.yaml at toy size: the neck cameras at 16x16."""
    config = {
        "robot": "robopanoptes",
        "follower": {"name": "follower", "port": str(run / "follower"), "approach_velocity": 4.0,
                     "calibration": str(CALIBRATION / "emulated_identity.json")},
        "cameras": {"max_age_s": 0.5, "devices": [
            {"name": n, "source": "twin", "device": str(run / "cameras.json"), "width": 16, "height": 16}
            for n in NECK]},
        "rollout": {"control_hz": 30, "obs_hz": 10, "max_velocity": 2.0, "max_duration_s": 60},
    }  # fmt: skip
    path.write_text(yaml.safe_dump(config))
    return path


def test_killing_the_server_mid_rollout_holds_the_follower_and_names_the_server(sysfs, tmp_path):
    from panoptes.serve.client import RemotePolicy

    robot = get_robot("robopanoptes")
    run = tmp_path / "twin"
    token = tmp_path / "token"
    token.write_text(TOKEN)
    checkpoint = tiny_checkpoint(tmp_path / "tiny.ckpt")
    cfg = TwinConfig(
        task="sweep-easy", width=16, height=16, cameras=tuple(NECK), camera_hz=10.0, expert_leader=False,
        task_overrides={"episode_seconds": 4.0}, run_dir=str(run),
    )  # fmt: skip
    n = robot.n_joints
    with SimTwin(cfg) as twin:
        # 1. run_rollout itself: the last target it sends is the position it read after the chunks stopped
        with serve_process(checkpoint, token) as (server, address, _):
            cams = tuple(CameraConfig(name=c, source="twin", device=str(run / "cameras.json"), width=16, height=16)
                         for c in NECK)  # fmt: skip
            follower = make_arm(str(run / "follower"), robot, sysfs, approach_velocity=4.0, retries=8)
            hw = HardwareConfig(follower=follower.config, cameras=CameraRigConfig(devices=cams, max_age_s=0.5),
                                rollout=RolloutConfig(max_duration_s=60.0))  # fmt: skip
            policy = RemotePolicy.connect(address, robot, token_file=str(token))
            with TappedRobot(hw, robot, follower=follower) as real:

                def kill_when_driving() -> None:
                    wait_for(lambda: twin.phase == "episode", timeout_s=60.0)
                    time.sleep(1.5)  # the policy drives the follower through the server
                    server.kill()

                threading.Thread(target=kill_when_driving, daemon=True).start()
                with pytest.raises(PolicyUnavailable, match=f"policy server {address} is not reachable"):
                    run_rollout(policy=policy, robot=real, config=hw.rollout, clock=MonotonicClock(),
                                blink_mode=policy.blink_mode)  # fmt: skip
                commands = [i for i, (kind, _) in enumerate(real.trace) if kind == "command"]
                assert len(commands) > 30  # it ran on the server's chunks first
                last = commands[-1]
                kind, position = real.trace[last - 1]
                assert kind == "read"  # read after the failure, then held there
                np.testing.assert_allclose(real.trace[last][1], np.clip(position, *robot.joint_limits.T))
            assert all(twin.follower.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(n))

        # 2. the command: it names the server, says the follower held, turns the torque off, exits 1
        wait_for(lambda: len(twin.stats.scores) == 1, timeout_s=20.0)  # that episode over: the next one is ours
        with serve_process(checkpoint, token) as (server, address, _):
            rollout = subprocess.Popen(
                [sys.executable, "-m", "panoptes.cli.main", "rollout", "--config",
                 str(twin_rollout_config(tmp_path / "twin.yaml", run)), "--policy-server", address,
                 "--token-file", str(token), "--threads", "1"],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
            try:
                wait_for(lambda: twin.phase == "episode" or rollout.poll() is not None, timeout_s=120.0)
                assert rollout.poll() is None, rollout.communicate()[1]
                time.sleep(1.5)
                server.kill()
                _, stderr = rollout.communicate(timeout=30)
            finally:
                if rollout.poll() is None:
                    rollout.kill()
        assert rollout.returncode == 1, stderr
        assert f"error: policy server {address} is not reachable" in stderr, stderr
        assert "the follower held where it was when the chunks stopped; its torque is off" in stderr
        assert all(twin.follower.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(n))
        assert twin.error is None
