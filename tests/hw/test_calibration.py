"""Calibration: offsets from the home pose, signs from a bend, stored in a file, used by the arm."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from panoptes_hw.dynamixel import ArmCalibration, CalibrationError, DynamixelArm, calibrate
from panoptes_hw.dynamixel.arm import ArmConfig

TICK = 2 * math.pi / 4096


def test_calibration_from_two_captures_through_the_bus(chain, robot, sysfs, tmp_path):
    offsets = np.array([30, -12, 0, 5, 80, -40, 2, 0, -7])
    signs = np.array([1, -1, 1, 1, -1, 1, 1, -1, 1])
    home = 2048 + offsets
    bent = home + signs * 400  # every joint bent about 35 deg in its positive direction
    cfg = ArmConfig(name="leader", port=chain.port, sysfs_root=str(sysfs))
    with DynamixelArm(cfg, robot) as arm:  # no calibration yet: raw ticks only
        chain.set_hand_positions(home)
        home_ticks = arm.read_state().ticks
        chain.set_hand_positions(bent)
        bent_ticks = arm.read_state().ticks
        assert arm.read_state().position is None
    cal = calibrate(
        arm="leader",
        model=cfg.model,
        ticks_per_turn=4096,
        servo_ids=cfg.ids,
        joint_names=robot.joint_names,
        home_ticks=home_ticks,
        positive_ticks=bent_ticks,
    )
    assert [j.offset_ticks for j in cal.joints] == offsets.tolist()
    assert [j.sign for j in cal.joints] == signs.tolist()
    path = cal.save(tmp_path / "leader.json")
    cfg.calibration = str(path)
    with DynamixelArm(cfg, robot) as arm:
        chain.set_hand_positions(home)
        assert arm.read_joints().position == pytest.approx(np.zeros(9), abs=1e-9)
        chain.set_hand_positions(bent)
        assert arm.read_joints().position == pytest.approx(np.full(9, 400 * TICK))
    ticks = cal.model_to_ticks(np.full(9, 400 * TICK))
    assert ticks == pytest.approx(bent)


def test_ambiguous_bend_and_mismatched_or_missing_file(robot, tmp_path):
    kwargs = dict(arm="a", model="XC330-M288-T", ticks_per_turn=4096, servo_ids=range(9), joint_names=robot.joint_names)
    with pytest.raises(CalibrationError, match=r"joint3 \(servo 3\) moved only 4.4 deg"):
        calibrate(home_ticks=[2048] * 9, positive_ticks=[2448] * 3 + [2098] + [2448] * 5, **kwargs)
    cal = calibrate(home_ticks=[2048] * 9, positive_ticks=[2448] * 9, **kwargs)
    with pytest.raises(CalibrationError, match="run `panoptes teleop calibrate` again"):
        cal.check_matches(list(range(1, 10)), robot.joint_names, "XC330-M288-T", "x.json")
    with pytest.raises(CalibrationError, match="does not exist; make it with"):
        ArmCalibration.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"version": 99}))
    with pytest.raises(CalibrationError, match="malformed"):
        ArmCalibration.load(bad)
