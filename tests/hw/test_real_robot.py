"""Checks on the real robot. Deselected by default (marker ``hardware``); run them with

    PANOPTES_HW_CONFIG=hardware_drivers/configs/robopanoptes.yaml pytest -m hardware tests/hw

with the arms powered, calibrated, and free to move a little."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from panoptes_hw.cameras import CameraRig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.config import load_hardware_config
from panoptes_hw.dynamixel import DynamixelArm

pytestmark = pytest.mark.hardware


@pytest.fixture(scope="module")
def config():
    path = os.environ.get("PANOPTES_HW_CONFIG")
    if not path:
        pytest.skip("set PANOPTES_HW_CONFIG to the robot's hardware config")
    return load_hardware_config(path)


def test_arms_answer_and_read_within_limits(config, robot):
    for arm_cfg in (config.follower, config.leader):
        if arm_cfg is None:
            continue
        with DynamixelArm(arm_cfg, robot) as arm:
            assert arm.latency_check is not None and arm.latency_check.ok, arm.latency_check.message
            state = arm.read_state()
            assert not state.faults, [f.describe() for f in state.faults]
            q = state.joint_state().position
            assert np.all(q >= robot.joint_limits[:, 0] - 0.2) and np.all(q <= robot.joint_limits[:, 1] + 0.2)
            times = []
            for _ in range(100):
                t0 = time.perf_counter()
                arm.read_state()
                times.append(time.perf_counter() - t0)
            assert np.percentile(times, 50) < 0.005  # latency timer at 1 ms, 4 Mbit/s


def test_follower_holds_and_moves_slowly(config, robot):
    with DynamixelArm(config.follower, robot) as arm:
        arm.enable_torque()
        start = arm.read_joints().position
        target = np.clip(start + 0.05, robot.joint_limits[:, 0], robot.joint_limits[:, 1])
        arm.approach(target, MonotonicClock())
        arm.approach(start, MonotonicClock())
        assert np.abs(arm.read_joints().position - start).max() < 0.05


def test_every_camera_streams_at_30_fps(config):
    with CameraRig(config.cameras) as rig:
        time.sleep(3.0)
        for _ in range(30):
            frames = rig.latest_frames()
            time.sleep(1 / 30)
        stats = rig.stats()
    assert all(f.valid for f in frames), [f.camera for f in frames if not f.valid]
    assert all(s.capture_fps > 25 for s in stats), {s.camera: round(s.capture_fps, 1) for s in stats}
