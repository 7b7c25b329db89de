"""Joint offsets and signs: servo ticks <-> model radians.

The servo's centre tick (ticks_per_turn / 2 = 2048) is pi rad, the straight pose, so for an ideal
servo ``model = servo_angle - pi``. Real horns are mounted a few ticks off and some servos face the
other way, so each joint carries an offset (ticks) and a sign:

    model = sign * ((ticks - offset) * 2*pi / ticks_per_turn - pi)
    ticks = (sign * model + pi) * ticks_per_turn / (2*pi) + offset

``calibrate`` makes them from two captures: the home pose (the snake straight) and a pose with
every joint bent in its positive direction (right-handed about the joint's home axis).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from panoptes_hw.dynamixel.errors import CalibrationError

CALIBRATION_VERSION = 1
MIN_BEND_RAD = math.radians(15)  # a joint that moved less than this between the captures is ambiguous


@dataclass(frozen=True, kw_only=True)
class JointCalibration:
    joint: str
    servo_id: int
    offset_ticks: int
    sign: int

    def __post_init__(self) -> None:
        if self.sign not in (1, -1):
            raise CalibrationError(f"joint {self.joint}: sign must be +1 or -1, got {self.sign!r}")


@dataclass(frozen=True, kw_only=True)
class ArmCalibration:
    arm: str
    model: str
    ticks_per_turn: int
    joints: tuple[JointCalibration, ...]
    created: str = ""

    @property
    def servo_ids(self) -> tuple[int, ...]:
        return tuple(j.servo_id for j in self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.joint for j in self.joints]

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, float]:
        offsets = np.array([j.offset_ticks for j in self.joints], dtype=np.float64)
        signs = np.array([j.sign for j in self.joints], dtype=np.float64)
        return offsets, signs, 2 * math.pi / self.ticks_per_turn

    def ticks_to_model(self, ticks: np.ndarray) -> np.ndarray:
        offsets, signs, k = self._arrays()
        return signs * ((np.asarray(ticks, dtype=np.float64) - offsets) * k - math.pi)

    def model_to_ticks(self, model: np.ndarray) -> np.ndarray:
        """Float ticks; round before writing."""
        offsets, signs, k = self._arrays()
        return (signs * np.asarray(model, dtype=np.float64) + math.pi) / k + offsets

    def rates_to_model(self, per_servo: np.ndarray) -> np.ndarray:
        """Velocities and currents change sign with the joint; they have no offset."""
        _, signs, _ = self._arrays()
        return signs * np.asarray(per_servo, dtype=np.float64)

    def check_matches(self, servo_ids: Sequence[int], joint_names: Sequence[str], model: str, path: str) -> None:
        if list(self.servo_ids) != list(servo_ids) or self.joint_names != list(joint_names) or self.model != model:
            raise CalibrationError(
                f"calibration {path} is for servos {list(self.servo_ids)} / joints {self.joint_names} ({self.model}), "
                f"but the arm is servos {list(servo_ids)} / joints {list(joint_names)} ({model}); "
                "run `panoptes teleop calibrate` again for this arm"
            )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        blob = {"version": CALIBRATION_VERSION, **asdict(self)}
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(blob, indent=1))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> ArmCalibration:
        path = Path(path)
        if not path.exists():
            raise CalibrationError(
                f"calibration file {path} does not exist; make it with "
                "`panoptes teleop calibrate --config CONFIG --arm ARM` (see hardware_drivers/README.md)"
            )
        try:
            blob = json.loads(path.read_text())
            if blob.pop("version", None) != CALIBRATION_VERSION:
                raise ValueError(f"version must be {CALIBRATION_VERSION}")
            joints = tuple(JointCalibration(**j) for j in blob.pop("joints"))
            return cls(joints=joints, **blob)
        except (ValueError, TypeError, KeyError) as e:
            raise CalibrationError(f"calibration file {path} is malformed ({e}); make it again") from None


def calibrate(
    *,
    arm: str,
    model: str,
    ticks_per_turn: int,
    servo_ids: Sequence[int],
    joint_names: Sequence[str],
    home_ticks: Sequence[float],
    positive_ticks: Sequence[float],
) -> ArmCalibration:
    """Offsets from the home pose, signs from the direction each joint moved towards positive."""
    home = np.asarray(home_ticks, dtype=np.float64)
    bent = np.asarray(positive_ticks, dtype=np.float64)
    if not (len(home) == len(bent) == len(servo_ids) == len(joint_names)):
        raise CalibrationError(
            f"need one reading per servo: {len(servo_ids)} servos, {len(home)} home and {len(bent)} bent readings"
        )
    min_ticks = MIN_BEND_RAD / (2 * math.pi) * ticks_per_turn
    joints = []
    for name, sid, h, b in zip(joint_names, servo_ids, home, bent):
        moved = b - h
        if abs(moved) < min_ticks:
            raise CalibrationError(
                f"{name} (servo {sid}) moved only {math.degrees(abs(moved) * 2 * math.pi / ticks_per_turn):.1f} deg "
                f"between the captures; bend it at least {math.degrees(MIN_BEND_RAD):.0f} deg in its positive "
                "direction and capture again"
            )
        joints.append(
            JointCalibration(
                joint=name,
                servo_id=int(sid),
                offset_ticks=int(round(h - ticks_per_turn / 2)),
                sign=1 if moved > 0 else -1,
            )
        )
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    return ArmCalibration(arm=arm, model=model, ticks_per_turn=ticks_per_turn, joints=tuple(joints), created=created)


def identity_calibration(
    *, arm: str, model: str, ticks_per_turn: int, servo_ids: Sequence[int], joint_names: Sequence[str]
) -> ArmCalibration:
    """Offsets 0 and signs +1: the ideal servo (what the emulator's servos are)."""
    joints = tuple(
        JointCalibration(joint=n, servo_id=int(i), offset_ticks=0, sign=1) for n, i in zip(joint_names, servo_ids)
    )
    return ArmCalibration(arm=arm, model=model, ticks_per_turn=ticks_per_turn, joints=joints, created="identity")
