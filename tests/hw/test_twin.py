"""The simulated twin at toy size: the unchanged hardware stack (arms over dynamixel-sdk on the twin's
ptys, the camera rig with its capture processes, the teleop session) drives the MuJoCo task."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from panoptes.data.writer import ShardWriter, read_manifest
from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import TeleopConfig
from panoptes_hw.dynamixel import Reg
from panoptes_hw.teleop import SessionState, TeleopEvent, TeleopSession
from panoptes_hw.twin import SimTwin, TwinConfig

from .conftest import make_arm
from .test_teleop import _drive, wait_for

CAMERAS = ("head_tip", "head_front")


def test_teleop_records_the_expert_through_the_twin_and_faults_reach_the_stack(robot, sysfs, tmp_path):
    cfg = TwinConfig(
        task="sweep-easy", width=16, height=16, cameras=CAMERAS, camera_hz=10.0, episodes=None,
        task_overrides={"episode_seconds": 3.0}, run_dir=str(tmp_path / "twin"),
    )  # fmt: skip
    with SimTwin(cfg) as twin:
        run = tmp_path / "twin"
        cams = tuple(CameraConfig(name=n, source="twin", device=str(run / "cameras.json"), width=16, height=16)
                     for n in CAMERAS)  # fmt: skip
        rig = CameraRig(CameraRigConfig(devices=cams, max_age_s=0.5))
        # more retries than the default: here the twin's servos share one interpreter with this test
        leader = make_arm(str(run / "leader"), robot, sysfs, name="leader", retries=8)
        follower = make_arm(str(run / "follower"), robot, sysfs, approach_velocity=4.0, retries=8)
        writer = ShardWriter(tmp_path / "demos", robot=robot, cameras=list(CAMERAS), source="teleop")
        with rig, leader, follower:
            session = TeleopSession(
                leader=leader, follower=follower, cameras=rig, writer=writer, config=TeleopConfig(),
                clock=MonotonicClock(),
            )  # fmt: skip
            session.prepare()
            gaps = []

            def tracking() -> bool:
                # the goals sent on the bus are the simulated actuators' targets, and the present
                # positions read on the bus are the simulated joints (each within a tick of motion)
                n = robot.n_joints
                gaps.append(np.abs(twin.env.data.ctrl[:n] - follower.last_goal).max())
                read = follower.read_joints().position
                gaps.append(np.abs(twin.env.read_joints().position - read).max())
                return session.episode_steps >= 12

            _drive(
                session,
                [
                    (TeleopEvent.START, lambda: True),
                    (TeleopEvent.STOP, tracking),
                    (TeleopEvent.QUIT, lambda: len(session.summary.saved) == 1),
                ],
            )
            assert np.median(gaps) < 0.05, gaps
            frames = rig.latest_frames()
            assert all(f.valid for f in frames) and all(f.seq > 0 for f in frames)
            assert all(0 < time.monotonic() - f.timestamp < 0.5 for f in frames)  # wall-clock capture time

            # faults reach the unchanged stack: an overheated joint, a stalled camera
            twin.stall_camera("head_front", 3.0)
            twin.overheat(3, 80.0)
            session2 = TeleopSession(
                leader=leader, follower=follower, cameras=rig, writer=writer, config=TeleopConfig(),
                clock=MonotonicClock(),
            )  # fmt: skip
            _drive(session2, [(TeleopEvent.QUIT, lambda: session2.state is SessionState.FAULTED)])
            assert any("servo 3 (joint3): overheating" in f for f in session2.summary.faults)
            wait_for(lambda: not rig.latest_frames()[1].valid, timeout_s=5.0)  # the mask the policy gets
            assert rig.latest_frames()[0].valid
            assert twin.follower.read_register(3, Reg.TORQUE_ENABLE) == 0
        wait_for(lambda: twin.stats.scores, timeout_s=10.0)  # an episode ended and was scored
        assert 0.0 <= twin.stats.scores[0]["score"] <= 1.0
        assert twin.error is None and twin.stats.real_time_factor > 0.5
    manifest = read_manifest(tmp_path / "demos")
    assert manifest["n_episodes"] == 1 and manifest["episodes"][0]["length"] >= 12


class HoldPolicy:
    """A stand-in policy: holds the arm at home, and notes the camera masks it was given."""

    camera_names = list(CAMERAS)
    T_o, T_p, T_a = 2, 16, 8

    def __init__(self) -> None:
        self.valid: list[np.ndarray] = []

    def predict_action(self, obs):
        self.valid.append(np.asarray(obs["camera_valid"])[0, -1].copy())
        time.sleep(0.02)
        return np.zeros((1, self.T_p, 9))


def test_each_rollout_gets_its_own_twin_episode_and_an_overheat_mid_rollout_stops_it(robot, sysfs, tmp_path):
    from panoptes_hw.config import HardwareConfig, RolloutConfig
    from panoptes_hw.dynamixel import ServoFaultError
    from panoptes_hw.robot import PanoptesRobot
    from panoptes_hw.rollout import run_rollout

    cfg = TwinConfig(
        task="sweep-easy", width=16, height=16, cameras=CAMERAS, camera_hz=10.0, expert_leader=False,
        task_overrides={"episode_seconds": 1.0}, run_dir=str(tmp_path / "twin"),
    )  # fmt: skip
    with SimTwin(cfg) as twin:
        run = tmp_path / "twin"
        cams = tuple(CameraConfig(name=n, source="twin", device=str(run / "cameras.json"), width=16, height=16)
                     for n in CAMERAS)  # fmt: skip
        follower = make_arm(str(run / "follower"), robot, sysfs, approach_velocity=4.0, retries=8)
        hw = HardwareConfig(
            follower=follower.config, cameras=CameraRigConfig(devices=cams, max_age_s=0.5),
            rollout=RolloutConfig(max_duration_s=1.6),
        )  # fmt: skip
        time.sleep(1.5)  # longer than an episode: without a rollout, none starts
        assert twin.phase == "wait" and not twin.stats.scores
        with PanoptesRobot(hw, robot, follower=follower) as real:
            result = run_rollout(policy=HoldPolicy(), robot=real, config=hw.rollout, clock=MonotonicClock())
            assert result.chunks >= 2
            wait_for(lambda: len(twin.stats.scores) == 1, timeout_s=5.0)  # the rollout's episode
            time.sleep(1.2)  # the torque is still on: no second episode starts for the same rollout
            assert len(twin.stats.scores) == 1 and twin.phase == "homing"
        # torque off at the end; the next rollout gets the next seed, and an overheat stops it
        policy = HoldPolicy()
        follower2 = make_arm(str(run / "follower"), robot, sysfs, approach_velocity=4.0, retries=8)
        hw.rollout.max_duration_s = 20.0
        with PanoptesRobot(hw, robot, follower=follower2) as real:
            threading.Timer(1.0, twin.overheat, args=(3, 80.0)).start()
            with pytest.raises(ServoFaultError, match=r"servo 3 \(joint3\): overheating"):
                run_rollout(policy=policy, robot=real, config=hw.rollout, clock=MonotonicClock())
        assert all(twin.follower.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(9))
        assert policy.valid and all(v.all() for v in policy.valid)  # the twin's cameras reached it
        wait_for(lambda: len(twin.stats.scores) == 2, timeout_s=5.0)
        assert [s["seed"] for s in twin.stats.scores] == [cfg.seed, cfg.seed + 1]
        assert twin.error is None


def test_hw_twin_waits_for_the_follower_torque_off_after_its_last_episode(robot, sysfs, tmp_path):
    """`panoptes hw twin --episodes 1`: after its last episode it stays until the rollout driving the
    follower turns the torque off, instead of pulling the port from under it."""
    import subprocess
    import sys

    run = tmp_path / "twin"
    twin = subprocess.Popen(
        [sys.executable, "-m", "panoptes.cli.main", "hw", "twin", "--task", "sweep-easy", "--episodes", "1",
         "--episode-seconds", "0.5", "--no-expert", "--size", "16", "--cameras", "1", "--run-dir", str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    out: list[str] = []
    threading.Thread(target=lambda: out.extend(twin.stdout), daemon=True).start()
    try:
        wait_for(lambda: (run / "cameras.json").exists() or twin.poll() is not None, timeout_s=60.0)
        assert twin.poll() is None, "the twin did not start"
        follower = make_arm(str(run / "follower"), robot, sysfs, approach_velocity=4.0, retries=8)
        with follower:
            follower.enable_torque()
            follower.approach(np.zeros(robot.n_joints), MonotonicClock())  # home, torque on: the episode starts
            wait_for(lambda: any('"episode": 0' in line for line in out), timeout_s=10.0)  # and is over
            time.sleep(6.0)  # (the twin used to shut down in about 3 s from here)
            assert twin.poll() is None and not any("real_time_factor" in line for line in out)
            follower.read_joints()  # the port is still there
        twin.wait(timeout=20)  # torque off: now it goes
    finally:
        if twin.poll() is None:
            twin.kill()
    assert twin.returncode == 0
    time.sleep(0.2)
    assert any("real_time_factor" in line for line in out)
