"""The hardware config files: the shipped examples load and fit the robot; mistakes are named."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from panoptes_hw.config import load_hardware_config

CONFIGS = Path(__file__).parents[2] / "hardware_drivers" / "configs"


@pytest.mark.parametrize("name", ["robopanoptes.yaml", "emulated.yaml"])
def test_example_configs_load_and_fit_the_robot(name, robot):
    cfg = load_hardware_config(CONFIGS / name)
    cfg.check(robot)
    assert [c.name for c in cfg.cameras.devices] == [c.name for c in robot.body_cameras]  # policy order
    flipped = [i for i, c in enumerate(cfg.cameras.devices) if c.rotate_180]
    assert flipped == [5, 7, 10, 12, 14, 16, 17, 19]  # the eight cameras mounted upside down (docs/robot.md)
    assert cfg.follower.baudrate == 4_000_000 and cfg.follower.operating_mode == 5
    assert Path(cfg.follower.calibration).is_absolute()  # resolved against the config's folder


def test_overrides_unknown_keys_and_bad_values(tmp_path, robot):
    cfg = load_hardware_config(CONFIGS / "emulated.yaml", ["follower.port=/dev/pts/77", "teleop.obs_hz=15"])
    assert cfg.follower.port == "/dev/pts/77" and cfg.teleop.obs_every == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"follower": {"port": "/dev/x", "baud": 1}}))
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['baud'\] in bad.yaml.follower; valid keys: .*baudrate"):
        load_hardware_config(bad)
    bad.write_text(yaml.safe_dump({"follower": {"port": "/dev/x", "operating_mode": 2}}))
    with pytest.raises(ValueError, match="operating_mode"):
        load_hardware_config(bad)
    bad.write_text(
        yaml.safe_dump({"follower": {"port": "/dev/x"}, "cameras": {"devices": [{"name": "nose", "source": "fake"}]}})
    )
    with pytest.raises(KeyError, match="has no camera 'nose'"):
        load_hardware_config(bad).check(robot)
    bad.write_text(yaml.safe_dump({"follower": {"port": "/dev/x"}, "teleop": {"obs_hz": 7}}))
    with pytest.raises(ValueError, match="whole number"):
        load_hardware_config(bad)


def test_servo_ids_default_to_one_per_joint_of_the_description(tmp_path):
    from panoptes.robot import get_robot

    layout = Path(__file__).parents[1] / "layouts" / "snake5.yaml"
    (tmp_path / "snake5.yaml").write_text(layout.read_text())
    path = tmp_path / "hw.yaml"
    path.write_text(
        yaml.safe_dump({"robot": "snake5.yaml", "follower": {"port": "/dev/x"}, "leader": {"port": "/dev/y"}})
    )
    cfg = load_hardware_config(path)
    assert cfg.robot == str(tmp_path / "snake5.yaml")  # resolved against the config's folder
    assert cfg.follower.ids == cfg.leader.ids == (0, 1, 2, 3, 4)
    cfg.check(get_robot(cfg.robot))
    path.write_text(yaml.safe_dump({"follower": {"port": "/dev/x"}}))
    assert load_hardware_config(path).follower.ids == tuple(range(9))  # robopanoptes
