"""Leader-follower recording end to end: emulated leader and follower arms on pseudo-terminals,
fake cameras through the capture processes and shared memory, the shard writer, and the training
pipeline reading the episode back."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from panoptes.config import DataConfig, ExperimentConfig, ObservationConfig, PolicyConfig, TrainConfig
from panoptes.data.reader import episode_sources, iter_step_chunks
from panoptes.data.validate import validate_dataset
from panoptes.data.writer import ShardWriter, read_manifest
from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import TeleopConfig
from panoptes_hw.dynamixel import Reg
from panoptes_hw.emulator import ServoChain
from panoptes_hw.teleop import SessionState, TeleopEvent, TeleopSession

from .conftest import make_arm

NECK = ["head_front", "head_back", "head_left", "head_right"]
TICK = 2 * math.pi / 4096


def leader_motion(t: float) -> list[float]:
    return [2048 + 120 * math.sin(2 * math.pi * 0.5 * t + k) for k in range(9)]


class Rig:
    """Leader and follower chains, arms, four fake neck cameras and a writer."""

    def __init__(self, robot, sysfs: Path, root: Path) -> None:
        self.leader_chain, self.follower_chain = ServoChain(), ServoChain()
        self.leader_chain.start()
        self.follower_chain.start()
        self.leader_chain.hand_motion = leader_motion
        self.leader = make_arm(self.leader_chain.port, robot, sysfs, name="leader")
        self.follower = make_arm(self.follower_chain.port, robot, sysfs, approach_velocity=4.0)
        cams = tuple(
            CameraConfig(name=n, source="fake", width=32, height=24, rotate_180=(n == "head_back")) for n in NECK
        )
        self.cameras = CameraRig(CameraRigConfig(devices=cams))
        self.writer = ShardWriter(root, robot=robot, cameras=NECK, source="teleop")

    def __enter__(self):
        self.cameras.connect()
        self.leader.connect()
        self.follower.connect()
        return self

    def __exit__(self, *exc):
        self.follower.disconnect()
        self.leader.disconnect()
        self.cameras.disconnect()
        self.leader_chain.stop()
        self.follower_chain.stop()

    def session(self, **kw) -> TeleopSession:
        return TeleopSession(
            leader=self.leader,
            follower=self.follower,
            cameras=self.cameras,
            writer=self.writer,
            config=TeleopConfig(),
            clock=kw.pop("clock", MonotonicClock()),
            **kw,
        )


def wait_for(condition, timeout_s: float = 15.0, why=lambda: "") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for the session {why()}"
        time.sleep(0.02)


def _drive(session: TeleopSession, script: list[tuple[TeleopEvent, object]]) -> None:
    """Run the session on a thread and feed it key events, as the CLI's terminal reader does; each
    event waits for its condition first (the machine may be busy: no fixed sleeps)."""
    thread = threading.Thread(target=session.run, daemon=True)
    thread.start()
    for event, condition in script:
        wait_for(condition)
        session.events.put(event)
    thread.join(timeout=10)
    assert not thread.is_alive()


def _experiment(root: Path) -> ExperimentConfig:
    return ExperimentConfig(
        name="teleop-readback",
        observation=ObservationConfig(variant="neck"),
        policy=PolicyConfig(T_o=2, T_p=4, T_a=2),
        data=DataConfig(path=str(root), batch_size=4, num_workers=0, shuffle_buffer=8),
        train=TrainConfig(seed=0),
    )


def test_teleop_records_an_episode_the_training_pipeline_reads(robot, sysfs, tmp_path):
    root = tmp_path / "demos"
    statuses = []
    with Rig(robot, sysfs, root) as rig:
        session = rig.session(on_status=statuses.append)
        session.prepare()  # torque on, slow approach to the leader
        _drive(
            session,
            [
                (TeleopEvent.START, lambda: True),
                (TeleopEvent.STOP, lambda: session.episode_steps >= 15),  # 1.5 s at 10 Hz
                (TeleopEvent.START, lambda: session.summary.saved),
                (TeleopEvent.DISCARD, lambda: session.episode_steps >= 4),
                (TeleopEvent.QUIT, lambda: session.summary.discarded),
            ],
        )
        session.close()
        follower_chain = rig.follower_chain
    assert session.summary.saved == ["ep000000"] and session.summary.discarded == ["ep000001"]
    assert all(follower_chain.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(9))  # torque off on exit
    # the live display saw the loop rate, the cameras and the episode count
    recording = [s for s in statuses if s.state is SessionState.RECORDING]
    assert recording and max(s.loop_hz for s in statuses) > 25
    assert [c.camera for c in statuses[-1].cameras] == NECK and statuses[-1].episodes_saved == 1
    assert statuses[-1].episodes_discarded == 1

    manifest = read_manifest(root)
    assert manifest["n_episodes"] == 1 and manifest["cameras"] == NECK and manifest["source"] == "teleop"
    length = manifest["episodes"][0]["length"]
    assert 15 <= length <= 17
    assert validate_dataset(root, robot).ok
    (src,) = episode_sources(root)
    chunks = list(iter_step_chunks(src, NECK, decode_batch=32))
    joints = np.concatenate([c.joints for c in chunks])
    action = np.concatenate([c.action for c in chunks])
    stamps = np.concatenate([c.timestamp for c in chunks])
    # 10 Hz on absolute deadlines: the typical interval is 0.1 s; on a loaded 2-core machine a single
    # tick may run late and the next one catches up (measured: 0.153 s then 0.038 s), so check that
    # every step stays near its slot on the 10 Hz grid rather than bounding single intervals.
    assert np.median(np.diff(stamps)) == pytest.approx(0.1, abs=0.01)
    slots = stamps[0] + 0.1 * np.arange(len(stamps))
    assert np.abs(stamps - slots).max() < 0.08
    assert np.abs(action).max() > 0.1  # the leader moved ...
    assert np.abs(joints - action).max() < 0.25  # ... and the follower tracked it
    assert all(c.camera_valid.all() for c in chunks)
    image = chunks[0].images[0]  # (N_cam, H, W, 3)
    assert image.shape == (4, 24, 32, 3)
    assert image[0, 0, 0, 1] > 200 and image[1, -1, -1, 1] > 200  # head_back recorded turned, once

    from panoptes.data.datamodule import DemoDataModule

    dm = DemoDataModule(_experiment(root), robot)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape[1:] == (2, 4, 24, 32, 3) and batch["action"].shape[1:] == (4, robot.n_joints)
    assert batch["camera_valid"].all()


class _InterruptAfter(MonotonicClock):
    """Ctrl-C arrives while the loop sleeps, after ``seconds``."""

    def __init__(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds

    def sleep_until(self, t: float) -> None:
        if time.monotonic() > self.deadline:
            raise KeyboardInterrupt
        super().sleep_until(t)


def test_fault_and_ctrl_c_leave_the_episode_for_the_user_to_keep_or_drop(robot, sysfs, tmp_path):
    root = tmp_path / "demos"
    with Rig(robot, sysfs, root) as rig:
        session = rig.session()
        session.prepare()
        thread = threading.Thread(target=session.run, daemon=True)
        thread.start()
        session.events.put(TeleopEvent.START)
        wait_for(lambda: session.episode_steps >= 8)
        rig.follower_chain.set_temperature(2, 78)  # overheats mid-episode
        wait_for(lambda: session.state is SessionState.FAULTED)
        steps_before_fault = session.episode_steps
        assert session.pending
        session.events.put(TeleopEvent.RECOVER)  # refused: the episode must be resolved first
        session.events.put(TeleopEvent.STOP)  # the user keeps what was recorded before the fault
        wait_for(lambda: session.summary.saved == ["ep000000"])
        assert session.state is SessionState.FAULTED
        assert "overheating" in session.summary.faults[0] and "78 °C" in session.summary.faults[0]
        rig.follower_chain.set_temperature(2, 40)
        session.events.put(TeleopEvent.RECOVER)  # reboot servo 2, approach the leader, track again
        wait_for(lambda: session.state is SessionState.IDLE, why=lambda: (session.state, session._message))
        assert not rig.follower.read_state().faults and rig.follower_chain.log.reboots[-1][1] == 2
        session.events.put(TeleopEvent.QUIT)
        thread.join(timeout=5)

        session2 = rig.session(clock=_InterruptAfter(0.8))
        session2.events.put(TeleopEvent.START)
        with pytest.raises(KeyboardInterrupt):
            session2.run()
        assert session2.pending
    # the arms are off and closed; the pending episode needs no hardware to be resolved
    assert session2.resolve_pending(save=False) == "ep000001"
    session2.close()
    session.close()
    manifest = read_manifest(root)
    assert [e["id"] for e in manifest["episodes"]] == ["ep000000"]
    assert manifest["episodes"][0]["length"] == steps_before_fault  # whole, up to the fault
    assert not list(root.glob(".*.tmp")) and validate_dataset(root, robot).ok


def test_a_crash_mid_episode_never_corrupts_earlier_episodes(robot, tmp_path):
    root = tmp_path / "demos"
    script = Path(__file__).with_name("crash_recorder.py")
    proc = subprocess.run([sys.executable, str(script), str(root)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr[-2000:]  # SIGKILL while recording episode 1
    assert list(root.glob(".ep000001.*.tar.tmp"))  # it died mid-episode
    writer = ShardWriter(root, robot=robot, cameras=["head_tip"], source="teleop")
    assert [e.id for e in writer.entries] == ["ep000000"]
    assert not list(root.glob(".*.tmp"))  # the half episode is gone
    assert validate_dataset(root, robot).ok


def test_r_while_hot_and_a_silent_servo_keep_the_session_faulted_then_resume(robot, sysfs, tmp_path, caplog):
    with Rig(robot, sysfs, tmp_path / "demos") as rig:
        session = rig.session()
        session.prepare()
        thread = threading.Thread(target=session.run, daemon=True)
        thread.start()
        fc = rig.follower_chain
        fc.set_temperature(2, 78)
        wait_for(lambda: session.state is SessionState.FAULTED)
        session.events.put(TeleopEvent.RECOVER)  # still hot: the reboot does not clear it
        wait_for(lambda: "still faulted" in session._message and fc.log.reboots)
        assert session.state is SessionState.FAULTED and thread.is_alive()
        goals = len(fc.log.goal_writes)
        time.sleep(0.3)
        assert len(fc.log.goal_writes) == goals  # nothing moves while faulted
        fc.set_temperature(2, 40)
        session.events.put(TeleopEvent.RECOVER)  # pressed again later, cooled: tracking again
        wait_for(lambda: session.state is SessionState.IDLE, why=lambda: (session.state, session._message))
        assert len(fc.log.reboots) == 2

        fc.silence(6)  # a loose cable
        wait_for(lambda: session.state is SessionState.FAULTED)
        assert any("servos [6] do not answer" in f for f in session.summary.faults) and thread.is_alive()
        fc.silence(6, False)  # it answers again: the session resumes by itself
        wait_for(lambda: session.state is SessionState.IDLE)
        assert "answer again" in session._message

        with caplog.at_level(logging.WARNING, logger="panoptes_hw"):
            session.events.put(TeleopEvent.START)
            wait_for(lambda: session.episode_steps >= 2)
            fc.set_input_voltage(4, 7.6)  # above Max Voltage Limit; factory Shutdown latches nothing
            wait_for(lambda: session.episode_steps >= 8)
            session.events.put(TeleopEvent.STOP)
            wait_for(lambda: len(session.summary.saved) == 1)
            session.events.put(TeleopEvent.START)  # a new episode: the warning comes once more
            wait_for(lambda: session.episode_steps >= 3)
            session.events.put(TeleopEvent.QUIT)
            thread.join(timeout=10)
        warnings = [r.getMessage() for r in caplog.records if "input voltage" in r.getMessage()]
        assert warnings.count("arm follower: servo 4 (joint4) input voltage 7.6 V is outside its limits 3.5-7.0 V; "
                              "check the power supply") == 2, warnings  # fmt: skip
        assert session.state is not SessionState.FAULTED  # a warning, not a fault
    session.close()
