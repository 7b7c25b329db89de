"""Hardware rollout through panoptes' runner: a tiny stand-in policy against the emulated follower
and fake cameras. Joint and velocity limits hold however wild the policy, camera failures reach the
policy as masks, the emergency stop stops and turns the torque off, and the rollout is recorded."""

from __future__ import annotations

import math
import queue
import threading
import time

import numpy as np
import pytest

from panoptes.data.validate import validate_dataset
from panoptes.data.writer import ShardWriter, read_manifest
from panoptes.interfaces import FrameSource, JointSink, JointSource
from panoptes_hw.cameras import CameraConfig, CameraRigConfig, FakeCameraConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import HardwareConfig, RolloutConfig
from panoptes_hw.dynamixel import Reg
from panoptes_hw.episodes import EpisodeStream
from panoptes_hw.robot import PanoptesRobot
from panoptes_hw.rollout import RolloutEvent, run_rollout

from .conftest import make_arm

TICK = 2 * math.pi / 4096


class WildPolicy:
    """Predicts 3 rad for every joint at once: far past the +pi/2 limit, and far too fast."""

    camera_names = ["head_front", "head_tip"]
    T_o, T_p, T_a = 2, 16, 8

    def __init__(self) -> None:
        self.valid: list[np.ndarray] = []
        self.calls = 0

    def predict_action(self, obs):
        assert tuple(obs["images"].shape[:3]) == (1, 2, 2) and tuple(obs["joints"].shape) == (1, 2, 9)
        self.valid.append(np.asarray(obs["camera_valid"])[0, -1].copy())
        self.calls += 1
        time.sleep(0.05)  # inference takes time: the runner runs it beside execution
        return np.full((1, self.T_p, 9), 3.0)


def test_rollout_respects_limits_masks_failures_records_and_estops(chain, robot, sysfs, tmp_path):
    cams = (
        CameraConfig(name="head_tip", source="fake", width=32, height=24),
        CameraConfig(
            name="head_front", source="fake", width=32, height=24, fake=FakeCameraConfig(stall_at_frame=20, stall_s=30)
        ),
    )
    cfg = HardwareConfig(
        follower=make_arm(chain.port, robot, sysfs).config,
        cameras=CameraRigConfig(devices=cams, stall_restart_s=30.0),
        rollout=RolloutConfig(max_velocity=2.0, max_duration_s=20.0),
    )
    follower = make_arm(chain.port, robot, sysfs)
    policy = WildPolicy()
    events: queue.Queue = queue.Queue()
    writer = ShardWriter(tmp_path / "evals", robot=robot, cameras=["head_tip", "head_front"], source="rollout")
    stream = EpisodeStream(writer)
    results = []
    with PanoptesRobot(cfg, robot, follower=follower) as real:
        t = threading.Thread(
            target=lambda: results.append(
                run_rollout(
                    policy=policy, robot=real, config=cfg.rollout, clock=MonotonicClock(), events=events, stream=stream
                )
            ),
            daemon=True,
        )
        t.start()
        deadline = time.monotonic() + 15
        while policy.calls < 6 and time.monotonic() < deadline:  # the stalled camera goes stale meanwhile
            time.sleep(0.05)
        n_writes = len(chain.log.goal_writes)
        events.put(RolloutEvent.ESTOP)
        t.join(timeout=5)
        assert not t.is_alive()
        assert all(chain.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(9))  # e-stop: torque off
        assert not real.follower.torque_enabled
    (result,) = results
    assert result.estopped and result.chunks >= 6 and result.ticks > 30
    assert len(chain.log.goal_writes) <= n_writes + 2 * 9  # nothing moved after the stop (the hold, at most)
    goals = np.array([[tick for _, i, tick in chain.log.goal_writes if i == j] for j in range(9)])  # (J, writes)
    assert goals.min() >= 1024 and goals.max() <= 3072  # +-pi/2: joint limits held
    assert np.abs(np.diff(goals, axis=1)).max() * TICK <= 2.0 / 30 + 2 * TICK  # max_velocity held, per tick
    assert goals.max() == 3072  # the arm went as far as allowed, and no further
    valid = np.array(policy.valid)  # (calls, N_cam) in policy order: head_front, head_tip
    assert valid[:, 1].all() and valid[0, 0] and not valid[-1, 0]  # the stalled camera reached the policy masked

    entry = stream.finish(save=True, info={"policy": "wild"})
    stream.close()
    assert entry is not None and entry.length >= 6
    manifest = read_manifest(tmp_path / "evals")
    assert manifest["n_episodes"] == 1 and validate_dataset(tmp_path / "evals", robot).ok
    assert np.max(np.abs(manifest["stats"]["action"]["max"])) <= math.pi / 2 + 1e-9


def test_policy_cameras_must_exist_on_the_robot(chain, robot, sysfs):
    cfg = HardwareConfig(
        follower=make_arm(chain.port, robot, sysfs).config,
        cameras=CameraRigConfig(devices=(CameraConfig(name="head_tip", source="fake", width=16, height=12),)),
    )
    with PanoptesRobot(cfg, robot, follower=make_arm(chain.port, robot, sysfs)) as real:
        assert isinstance(real, FrameSource) and isinstance(real, JointSource) and isinstance(real, JointSink)
        with pytest.raises(KeyError, match="head_front"):
            run_rollout(policy=WildPolicy(), robot=real, config=cfg.rollout, clock=MonotonicClock())
