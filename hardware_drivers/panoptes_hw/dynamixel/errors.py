"""What can go wrong on a Dynamixel bus, as exceptions and records a caller can act on."""

from __future__ import annotations

from dataclasses import dataclass

from panoptes.errors import UserError
from panoptes_hw.dynamixel.control_table import HardwareError

_FAULT_WORDS = {
    HardwareError.INPUT_VOLTAGE: "input voltage error",
    HardwareError.MOTOR_HALL_SENSOR: "motor hall sensor error",
    HardwareError.OVERHEATING: "overheating",
    HardwareError.MOTOR_ENCODER: "motor encoder error",
    HardwareError.ELECTRICAL_SHOCK: "electrical shock / insufficient power",
    HardwareError.OVERLOAD: "overload",
}


class DynamixelError(UserError, RuntimeError):
    """Base class of every Dynamixel driver error: a hardware fault the user acts on (the CLI prints
    its message without a traceback)."""


class CommunicationError(DynamixelError):
    """A transaction failed (timeout, CRC error, no reply) after every retry."""

    def __init__(self, message: str, *, servo_ids: tuple[int, ...], result: int, attempts: int) -> None:
        super().__init__(message)
        self.servo_ids = servo_ids
        self.result = result
        self.attempts = attempts


class StatusPacketError(DynamixelError):
    """A servo answered, and its status packet reports an instruction error (access, range...)."""

    def __init__(self, message: str, *, servo_id: int, error: int) -> None:
        super().__init__(message)
        self.servo_id = servo_id
        self.error = error


class SetupError(DynamixelError):
    """The chain is not what the config says, or a value did not read back as written."""


class TorqueOffError(DynamixelError):
    """Turning the torque off could not be confirmed: these servos may still hold torque."""

    def __init__(self, message: str, *, servo_ids: tuple[int, ...]) -> None:
        super().__init__(message)
        self.servo_ids = servo_ids


class CalibrationError(DynamixelError):
    """The calibration file is missing, malformed, or made for other servos."""


@dataclass(frozen=True, kw_only=True, slots=True)
class ServoFault:
    """A servo's Hardware Error Status, with the readings that explain it."""

    servo_id: int
    joint: str
    flags: HardwareError
    temperature_c: float
    voltage_v: float
    temperature_limit_c: float
    voltage_range_v: tuple[float, float]

    @property
    def overheating(self) -> bool:
        return bool(self.flags & HardwareError.OVERHEATING)

    def describe(self) -> str:
        words = [w for bit, w in _FAULT_WORDS.items() if self.flags & bit] or [f"unknown bits 0x{int(self.flags):02x}"]
        text = f"servo {self.servo_id} ({self.joint}): {', '.join(words)}"
        details = []
        if self.flags & HardwareError.OVERHEATING:
            details.append(f"temperature {self.temperature_c:.0f} °C, limit {self.temperature_limit_c:.0f} °C")
        if self.flags & (HardwareError.INPUT_VOLTAGE | HardwareError.ELECTRICAL_SHOCK):
            lo, hi = self.voltage_range_v
            details.append(f"input voltage {self.voltage_v:.1f} V, allowed {lo:.1f}-{hi:.1f} V")
        if self.flags & HardwareError.OVERLOAD:
            details.append(f"temperature {self.temperature_c:.0f} °C")
        return text + (f" ({'; '.join(details)})" if details else "")

    def advice(self) -> str:
        if self.overheating:
            return (
                "let the servo cool (about 20 minutes, torque off), slow the motion down, then reboot it "
                "(the 'r' key in `panoptes teleop record`); see hardware_drivers/README.md, 'When a servo overheats'"
            )
        if self.flags & (HardwareError.INPUT_VOLTAGE | HardwareError.ELECTRICAL_SHOCK):
            return "check the power supply and the cable to this servo, then reboot it"
        if self.flags & HardwareError.OVERLOAD:
            return "free the joint (it is blocked or pushing too hard), then reboot it"
        return "check the servo and its cable, then reboot it"


class ServoFaultError(DynamixelError):
    """One or more servos report a hardware error."""

    def __init__(self, faults: tuple[ServoFault, ...]) -> None:
        self.faults = faults
        super().__init__("; ".join(f"{f.describe()}: {f.advice()}" for f in faults))
