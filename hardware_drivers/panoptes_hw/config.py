"""The hardware config file: the arms, the cameras, teleoperation and rollout settings, in one YAML.

Unknown keys raise with the valid ones listed; relative calibration and fake-camera file paths are
resolved against the config file's folder. ``key.sub=value`` overrides apply on top (for example
``follower.port=/dev/pts/3`` to point at an emulator).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any

import yaml

from panoptes.config import apply_overrides
from panoptes.robot.description import RobotDescription
from panoptes_hw.cameras.config import CameraConfig, CameraRigConfig, CameraSourceKind
from panoptes_hw.dynamixel.arm import ArmConfig


class InterruptChoice(StrEnum):
    ASK = "ask"  # Ctrl-C during an episode: ask whether to keep it
    SAVE = "save"
    DISCARD = "discard"


@dataclass(kw_only=True)
class TeleopConfig:
    control_hz: float = 30.0  # the follower tracks the leader at this rate
    obs_hz: float = 10.0  # observations and actions are recorded at this rate
    output: str = "data/teleop"
    task: str | None = None
    jpeg_quality: int = 90
    max_episode_s: float = 120.0  # an episode this long stops (and is saved) by itself
    on_interrupt: InterruptChoice = InterruptChoice.ASK
    max_pending_steps: int = 20  # steps queued for JPEG encoding (19 MB each at 21 x 640x480) before the loop waits

    def __post_init__(self) -> None:
        self.on_interrupt = InterruptChoice(self.on_interrupt)
        if self.control_hz <= 0 or self.obs_hz <= 0 or self.obs_hz > self.control_hz:
            raise ValueError(
                f"teleop needs 0 < obs_hz <= control_hz, got obs_hz={self.obs_hz}, control_hz={self.control_hz}"
            )
        ratio = self.control_hz / self.obs_hz
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"teleop.control_hz / obs_hz must be a whole number (30 / 10 = 3), got {ratio}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"teleop.jpeg_quality must be in 1..100, got {self.jpeg_quality}")

    @property
    def obs_every(self) -> int:
        return round(self.control_hz / self.obs_hz)


@dataclass(kw_only=True)
class RolloutConfig:
    control_hz: float = 30.0
    obs_hz: float = 10.0
    start_pose: tuple[float, ...] | None = None  # model radians; None: the home pose (all zeros)
    max_velocity: float = 2.0  # rad/s, enforced on every executed action
    max_duration_s: float = 60.0
    record: str | None = None  # a dataset folder to record rollouts into, for evaluation
    num_inference_steps: int | None = None

    def __post_init__(self) -> None:
        if self.start_pose is not None:
            self.start_pose = tuple(float(x) for x in self.start_pose)
        if self.max_velocity <= 0 or self.control_hz <= 0 or self.obs_hz <= 0:
            raise ValueError("rollout.max_velocity, control_hz and obs_hz must be > 0")


@dataclass(kw_only=True)
class HardwareConfig:
    robot: str = "robopanoptes"
    follower: ArmConfig
    leader: ArmConfig | None = None
    cameras: CameraRigConfig = field(default_factory=CameraRigConfig)
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)

    def check(self, robot: RobotDescription) -> None:
        """Every camera is one of the robot's, every arm has one servo per joint."""
        for cam in self.cameras.devices:
            robot.camera(cam.name)  # raises with the robot's camera names
        for arm in (self.follower, self.leader):
            if arm is not None and len(arm.ids) != robot.n_joints:
                raise ValueError(f"arm {arm.name!r} has {len(arm.ids)} ids for {robot.n_joints} joints")
        if self.rollout.start_pose is not None and len(self.rollout.start_pose) != robot.n_joints:
            raise ValueError(
                f"rollout.start_pose has {len(self.rollout.start_pose)} angles for {robot.n_joints} joints"
            )
        if self.leader is not None and self.leader.port == self.follower.port:
            raise ValueError(f"leader and follower share the port {self.follower.port}; each arm has its own adapter")


# ---- building from plain data -------------------------------------------------------------------


def build(cls: type, data: Any, where: str) -> Any:
    """Dataclass ``cls`` from nested mappings: optional and tuple-of dataclasses included."""
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(names)}")
    kwargs = {k: _value(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None


def _value(hint: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _value(inner[0], value, where) if len(inner) == 1 else value
    if dataclasses.is_dataclass(hint):
        return build(hint, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where} must be a list, got {value!r}")
        item = args[0] if args else Any
        if dataclasses.is_dataclass(item):
            return tuple(build(item, v, f"{where}[{i}]") for i, v in enumerate(value))
        return tuple(value)
    if isinstance(hint, type) and issubclass(hint, Enum):
        try:
            return hint(value)
        except ValueError:
            raise ValueError(f"{where} must be one of {[m.value for m in hint]}, got {value!r}") from None
    if hint is bool and not isinstance(value, bool):
        raise ValueError(f"{where} must be true or false, got {value!r}")
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"{where} must be an integer, got {value!r}")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str and not isinstance(value, str):
        raise ValueError(f"{where} must be a string, got {value!r}")
    return value


def _resolve(base: Path, path: str | None) -> str | None:
    if path is None or Path(path).is_absolute():
        return path
    return str((base / path).resolve())


def _servo_ids_from_description(data: dict[str, Any], base: Path) -> None:
    """An arm that lists no ``ids`` gets one servo per joint of the robot description, ids 0..J-1."""
    arms = [data.get(k) for k in ("follower", "leader")]
    if not any(isinstance(a, dict) and "ids" not in a for a in arms):
        return
    from panoptes.robot import get_robot
    from panoptes.robot.layout import is_layout_path

    name = str(data.get("robot", HardwareConfig.robot))
    if is_layout_path(name) and not Path(name).is_absolute():
        name = str(base / name)  # a layout file next to the hardware config
        data["robot"] = name
    n_joints = get_robot(name).n_joints
    for arm in arms:
        if isinstance(arm, dict) and "ids" not in arm:
            arm["ids"] = list(range(n_joints))


def load_hardware_config(path: str | Path, overrides: list[str] = ()) -> HardwareConfig:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"hardware config {path} does not exist (examples: hardware_drivers/configs/)")
    data = yaml.safe_load(path.read_text()) or {}
    data = apply_overrides(data, list(overrides))
    _servo_ids_from_description(data, path.resolve().parent)
    cfg = build(HardwareConfig, data, path.name)
    base = path.resolve().parent
    for arm in (cfg.follower, cfg.leader):
        if arm is not None:
            arm.calibration = _resolve(base, arm.calibration)
    for cam in cfg.cameras.devices:
        if cam.source is CameraSourceKind.FAKE and cam.fake is not None:
            cam.fake.file = _resolve(base, cam.fake.file)
    return cfg


__all__ = [
    "CameraConfig",
    "HardwareConfig",
    "InterruptChoice",
    "RolloutConfig",
    "TeleopConfig",
    "build",
    "load_hardware_config",
]
