"""Shared fixtures: emulated servo chains on pseudo-terminals, arms over them, small fake cameras."""

from __future__ import annotations

from pathlib import Path

import pytest

# A broken or missing hardware package fails the suite: a skip here would make a broken install look
# like a pass.
try:
    import panoptes_hw  # noqa: F401
except ImportError as e:
    raise ImportError(
        f"tests/hw needs the hardware package panoptes_hw, which does not import ({e}). Install it with "
        "`pip install --no-deps -e hardware_drivers` (`make install` does), or leave tests/hw out of the run."
    ) from e

from panoptes.robot import get_robot  # noqa: E402
from panoptes_hw.cameras import CameraConfig, CameraRigConfig, FakeCameraConfig  # noqa: E402
from panoptes_hw.dynamixel import ArmConfig, DynamixelArm, identity_calibration  # noqa: E402
from panoptes_hw.emulator import EmulatorConfig, ServoChain  # noqa: E402


@pytest.fixture(scope="session")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture
def chain():
    with ServoChain(EmulatorConfig()) as c:
        yield c


@pytest.fixture
def sysfs(tmp_path: Path) -> Path:
    """An empty fake /sys: no latency timer file, as for a pseudo-terminal."""
    root = tmp_path / "sys"
    root.mkdir()
    return root


def make_arm(port: str, robot, sysfs: Path, name: str = "follower", **overrides) -> DynamixelArm:
    cfg = ArmConfig(name=name, port=port, sysfs_root=str(sysfs), **overrides)
    cal = identity_calibration(
        arm=name, model=cfg.model, ticks_per_turn=4096, servo_ids=cfg.ids, joint_names=robot.joint_names
    )
    return DynamixelArm(cfg, robot, cal)


@pytest.fixture
def arm(chain, robot, sysfs):
    a = make_arm(chain.port, robot, sysfs)
    with a:
        yield a


def fake_cameras(robot, n: int = 3, size=(48, 64), **fake_kwargs) -> list[CameraConfig]:
    """``n`` small fake cameras named after the robot's first cameras."""
    names = robot.camera_names[:n]
    return [
        CameraConfig(
            name=name,
            source="fake",
            width=size[1],
            height=size[0],
            fake=FakeCameraConfig(**fake_kwargs.get(name, {})),
        )
        for name in names
    ]


def rig_config(cams, **kw) -> CameraRigConfig:
    return CameraRigConfig(devices=tuple(cams), **kw)
