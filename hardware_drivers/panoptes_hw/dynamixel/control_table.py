"""Dynamixel control tables as data, register names as constants.

Addresses, sizes, access, initial values and ranges are the model's page of ROBOTIS's e-Manual
(checked row by row; see each model's docstring). The emulator boots with the ``initial`` values
and checks writes against the ranges; the driver writes every value it depends on and reads it
back, so a default that differs on a real servo does no harm.

More models register through ``control_tables`` (entry-point group ``panoptes.dynamixel_models``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag, StrEnum

from panoptes.registry import Registry


class Reg(StrEnum):
    """Register names. Drivers, the emulator and tests use these, never free strings."""

    MODEL_NUMBER = "model_number"
    MODEL_INFORMATION = "model_information"
    FIRMWARE_VERSION = "firmware_version"
    ID = "id"
    BAUD_RATE = "baud_rate"
    RETURN_DELAY_TIME = "return_delay_time"
    DRIVE_MODE = "drive_mode"
    OPERATING_MODE = "operating_mode"
    SECONDARY_ID = "secondary_id"
    PROTOCOL_TYPE = "protocol_type"
    HOMING_OFFSET = "homing_offset"
    MOVING_THRESHOLD = "moving_threshold"
    TEMPERATURE_LIMIT = "temperature_limit"
    MAX_VOLTAGE_LIMIT = "max_voltage_limit"
    MIN_VOLTAGE_LIMIT = "min_voltage_limit"
    PWM_LIMIT = "pwm_limit"
    CURRENT_LIMIT = "current_limit"
    VELOCITY_LIMIT = "velocity_limit"
    MAX_POSITION_LIMIT = "max_position_limit"
    MIN_POSITION_LIMIT = "min_position_limit"
    STARTUP_CONFIGURATION = "startup_configuration"
    PWM_SLOPE = "pwm_slope"
    SHUTDOWN = "shutdown"
    TORQUE_ENABLE = "torque_enable"
    LED = "led"
    STATUS_RETURN_LEVEL = "status_return_level"
    REGISTERED_INSTRUCTION = "registered_instruction"
    HARDWARE_ERROR_STATUS = "hardware_error_status"
    VELOCITY_I_GAIN = "velocity_i_gain"
    VELOCITY_P_GAIN = "velocity_p_gain"
    POSITION_D_GAIN = "position_d_gain"
    POSITION_I_GAIN = "position_i_gain"
    POSITION_P_GAIN = "position_p_gain"
    FEEDFORWARD_2ND_GAIN = "feedforward_2nd_gain"
    FEEDFORWARD_1ST_GAIN = "feedforward_1st_gain"
    BUS_WATCHDOG = "bus_watchdog"
    GOAL_PWM = "goal_pwm"
    GOAL_CURRENT = "goal_current"
    GOAL_VELOCITY = "goal_velocity"
    PROFILE_ACCELERATION = "profile_acceleration"
    PROFILE_VELOCITY = "profile_velocity"
    GOAL_POSITION = "goal_position"
    REALTIME_TICK = "realtime_tick"
    MOVING = "moving"
    MOVING_STATUS = "moving_status"
    PRESENT_PWM = "present_pwm"
    PRESENT_CURRENT = "present_current"
    PRESENT_VELOCITY = "present_velocity"
    PRESENT_POSITION = "present_position"
    VELOCITY_TRAJECTORY = "velocity_trajectory"
    POSITION_TRAJECTORY = "position_trajectory"
    PRESENT_INPUT_VOLTAGE = "present_input_voltage"
    PRESENT_TEMPERATURE = "present_temperature"
    BACKUP_READY = "backup_ready"


class Access(StrEnum):
    R = "R"
    RW = "RW"


class OperatingMode(IntEnum):
    CURRENT = 0
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    CURRENT_BASED_POSITION = 5
    PWM = 16


class HardwareError(IntFlag):
    """Bits of Hardware Error Status (70). The servo latches them until it is rebooted."""

    INPUT_VOLTAGE = 0x01
    MOTOR_HALL_SENSOR = 0x02
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


@dataclass(frozen=True, kw_only=True)
class Register:
    name: Reg
    address: int
    size: int  # bytes: 1, 2 or 4
    access: Access
    eeprom: bool  # EEPROM registers can be written only with torque off
    initial: int = 0
    signed: bool = False
    valid: tuple[int, ...] | None = None  # a closed set of legal values
    low: int | None = None  # legal range, inclusive
    high: int | None = None
    bound: Reg | None = None  # the value must also lie within +-(this register's value): Goal Current etc.

    def __post_init__(self) -> None:
        if self.size not in (1, 2, 4):
            raise ValueError(f"register {self.name.value}: size must be 1, 2 or 4 bytes, got {self.size}")

    def check(self, value: int) -> bool:
        if self.valid is not None and value not in self.valid:
            return False
        if self.low is not None and value < self.low:
            return False
        return not (self.high is not None and value > self.high)

    def encode(self, value: int) -> bytes:
        return int(value).to_bytes(self.size, "little", signed=self.signed and value < 0)

    def decode(self, raw: bytes | bytearray | list[int]) -> int:
        return int.from_bytes(bytes(raw[: self.size]), "little", signed=self.signed)


@dataclass(frozen=True, kw_only=True)
class ControlTable:
    model: str
    model_number: int
    registers: Mapping[Reg, Register]
    ticks_per_turn: int = 4096
    velocity_unit_rpm: float = 0.229
    current_unit_ma: float = 1.0
    voltage_unit_v: float = 0.1
    baud_rates: Mapping[int, int] = field(default_factory=dict)  # bit/s -> Baud Rate (8) register value

    def __getitem__(self, reg: Reg) -> Register:
        try:
            return self.registers[reg]
        except KeyError:
            raise KeyError(f"model {self.model} has no register {reg.value!r}") from None

    @property
    def radians_per_tick(self) -> float:
        return 2 * math.pi / self.ticks_per_turn

    @property
    def size(self) -> int:
        """Bytes of control-table memory: one past the last register."""
        return max(r.address + r.size for r in self.registers.values())

    def block(self, regs: Iterable[Reg]) -> tuple[int, int]:
        """(start address, length) of the smallest contiguous block holding every register."""
        rs = [self[r] for r in regs]
        start = min(r.address for r in rs)
        return start, max(r.address + r.size for r in rs) - start

    def decode_from_block(self, reg: Reg, start: int, data: bytes | bytearray) -> int:
        r = self[reg]
        off = r.address - start
        return r.decode(data[off : off + r.size])

    def registers_in(self, address: int, length: int) -> list[Register]:
        """Registers overlapping [address, address + length)."""
        end = address + length
        return sorted(
            (r for r in self.registers.values() if r.address < end and address < r.address + r.size),
            key=lambda r: r.address,
        )


def _table(model: str, model_number: int, rows: list[tuple], **units) -> ControlTable:
    regs: dict[Reg, Register] = {}
    for row in rows:
        name, address, size, access, eeprom, initial, *rest = row
        extra = rest[0] if rest else {}
        regs[name] = Register(
            name=name, address=address, size=size, access=Access(access), eeprom=eeprom, initial=initial, **extra
        )
    return ControlTable(model=model, model_number=model_number, registers=regs, **units)


_SIGNED = {"signed": True}
_GAIN = {"low": 0, "high": 16383}
_XC330_BAUD_RATES = {9600: 0, 57600: 1, 115200: 2, 1_000_000: 3, 2_000_000: 4, 3_000_000: 5, 4_000_000: 6}
EXTENDED_POSITION_RANGE = 1_048_575  # Goal Position in extended and current-based position modes: +-256 rev

control_tables: Registry = Registry("dynamixel_models", "Dynamixel model")


@control_tables.register("XC330-M288-T")
def xc330_m288_t() -> ControlTable:
    """XC330-M288-T (model number 1240), every row as the ROBOTIS e-Manual gives it
    (https://emanual.robotis.com/docs/en/dxl/x/xc330-m288/, source docs/en/dxl/x/xc330-m288.md in
    github.com/ROBOTIS-GIT/emanual): address, size, access, initial value and range. Goal PWM,
    Current and Velocity are bounded by PWM Limit, Current Limit and Velocity Limit (``bound``); Goal
    Position by the position limits in position mode and by +-1,048,575 in the extended and
    current-based position modes (the emulator applies both). The e-Manual gives no initial value
    for the goal and present registers: the ones here are what the emulator boots with. Indirect
    Address/Data (168-227) are not listed (the driver does not use them)."""
    rows = [
        # name, address, size, access, eeprom, initial[, checks]
        (Reg.MODEL_NUMBER, 0, 2, "R", True, 1240),
        (Reg.MODEL_INFORMATION, 2, 4, "R", True, 0),
        (Reg.FIRMWARE_VERSION, 6, 1, "R", True, 52),
        (Reg.ID, 7, 1, "RW", True, 1, {"low": 0, "high": 252}),
        (Reg.BAUD_RATE, 8, 1, "RW", True, 1, {"low": 0, "high": 6}),
        (Reg.RETURN_DELAY_TIME, 9, 1, "RW", True, 250, {"low": 0, "high": 254}),  # unit 2 us
        (Reg.DRIVE_MODE, 10, 1, "RW", True, 0, {"low": 0, "high": 5}),
        (Reg.OPERATING_MODE, 11, 1, "RW", True, 3, {"valid": tuple(int(m) for m in OperatingMode)}),
        (Reg.SECONDARY_ID, 12, 1, "RW", True, 255, {"low": 0, "high": 252}),  # initial 255: not in use
        (Reg.PROTOCOL_TYPE, 13, 1, "RW", True, 2, {"valid": (2, 20, 21, 22)}),  # 2.0, S.BUS, iBUS, RC-PWM
        (Reg.HOMING_OFFSET, 20, 4, "RW", True, 0, {"signed": True, "low": -1_044_479, "high": 1_044_479}),
        (Reg.MOVING_THRESHOLD, 24, 4, "RW", True, 10, {"low": 0, "high": 1023}),  # 0.229 rpm
        (Reg.TEMPERATURE_LIMIT, 31, 1, "RW", True, 70, {"low": 0, "high": 100}),  # degC
        (Reg.MAX_VOLTAGE_LIMIT, 32, 2, "RW", True, 70, {"low": 31, "high": 70}),  # 0.1 V
        (Reg.MIN_VOLTAGE_LIMIT, 34, 2, "RW", True, 35, {"low": 31, "high": 70}),
        (Reg.PWM_LIMIT, 36, 2, "RW", True, 885, {"low": 0, "high": 885}),  # 0.113 %
        (Reg.CURRENT_LIMIT, 38, 2, "RW", True, 2352, {"low": 0, "high": 2352}),  # 1 mA
        (Reg.VELOCITY_LIMIT, 44, 4, "RW", True, 350, {"low": 0, "high": 2047}),  # 0.229 rpm
        (Reg.MAX_POSITION_LIMIT, 48, 4, "RW", True, 4095, {"low": 0, "high": 4095}),
        (Reg.MIN_POSITION_LIMIT, 52, 4, "RW", True, 0, {"low": 0, "high": 4095}),
        (Reg.STARTUP_CONFIGURATION, 60, 1, "RW", True, 0, {"low": 0, "high": 3}),  # bits 0-1
        (Reg.PWM_SLOPE, 62, 1, "RW", True, 140, {"low": 1, "high": 255}),  # 1.977 mV/ms
        (Reg.SHUTDOWN, 63, 1, "RW", True, 52),  # 0x34: overload | electrical shock | overheating
        (Reg.TORQUE_ENABLE, 64, 1, "RW", False, 0, {"valid": (0, 1)}),
        (Reg.LED, 65, 1, "RW", False, 0, {"valid": (0, 1)}),
        (Reg.STATUS_RETURN_LEVEL, 68, 1, "RW", False, 2, {"valid": (0, 1, 2)}),
        (Reg.REGISTERED_INSTRUCTION, 69, 1, "R", False, 0),
        (Reg.HARDWARE_ERROR_STATUS, 70, 1, "R", False, 0),
        (Reg.VELOCITY_I_GAIN, 76, 2, "RW", False, 1600, _GAIN),
        (Reg.VELOCITY_P_GAIN, 78, 2, "RW", False, 50, _GAIN),
        (Reg.POSITION_D_GAIN, 80, 2, "RW", False, 500, _GAIN),
        (Reg.POSITION_I_GAIN, 82, 2, "RW", False, 0, _GAIN),
        (Reg.POSITION_P_GAIN, 84, 2, "RW", False, 1100, _GAIN),
        (Reg.FEEDFORWARD_2ND_GAIN, 88, 2, "RW", False, 0, _GAIN),
        (Reg.FEEDFORWARD_1ST_GAIN, 90, 2, "RW", False, 0, _GAIN),
        (Reg.BUS_WATCHDOG, 98, 1, "RW", False, 0, {"low": 0, "high": 127}),  # 20 ms; 0 disables it
        (Reg.GOAL_PWM, 100, 2, "RW", False, 885, {"signed": True, "bound": Reg.PWM_LIMIT}),
        (Reg.GOAL_CURRENT, 102, 2, "RW", False, 2352, {"signed": True, "bound": Reg.CURRENT_LIMIT}),
        (Reg.GOAL_VELOCITY, 104, 4, "RW", False, 0, {"signed": True, "bound": Reg.VELOCITY_LIMIT}),
        (Reg.PROFILE_ACCELERATION, 108, 4, "RW", False, 0, {"low": 0, "high": 32767}),
        (Reg.PROFILE_VELOCITY, 112, 4, "RW", False, 0, {"low": 0, "high": 32767}),
        (Reg.GOAL_POSITION, 116, 4, "RW", False, 2048, _SIGNED),  # range by mode: see the docstring
        (Reg.REALTIME_TICK, 120, 2, "R", False, 0),
        (Reg.MOVING, 122, 1, "R", False, 0),
        (Reg.MOVING_STATUS, 123, 1, "R", False, 0),
        (Reg.PRESENT_PWM, 124, 2, "R", False, 0, _SIGNED),
        (Reg.PRESENT_CURRENT, 126, 2, "R", False, 0, _SIGNED),
        (Reg.PRESENT_VELOCITY, 128, 4, "R", False, 0, _SIGNED),
        (Reg.PRESENT_POSITION, 132, 4, "R", False, 2048, _SIGNED),
        (Reg.VELOCITY_TRAJECTORY, 136, 4, "R", False, 0, _SIGNED),
        (Reg.POSITION_TRAJECTORY, 140, 4, "R", False, 0, _SIGNED),
        (Reg.PRESENT_INPUT_VOLTAGE, 144, 2, "R", False, 50),  # 0.1 V
        (Reg.PRESENT_TEMPERATURE, 146, 1, "R", False, 30),  # degC
        (Reg.BACKUP_READY, 147, 1, "R", False, 0),
    ]
    return _table(
        "XC330-M288-T",
        1240,
        rows,
        velocity_unit_rpm=0.229,
        current_unit_ma=1.0,
        voltage_unit_v=0.1,
        baud_rates=_XC330_BAUD_RATES,
    )


def get_control_table(model: str) -> ControlTable:
    """The control table of a model by name; an unknown name raises with the known ones."""
    return control_tables.get(model)()


# What the arm reads in its one sync read per cycle: one contiguous block from Hardware Error Status
# (70) to Present Temperature (146), so fault bits, temperature and voltage come with every reading.
STATE_REGISTERS: tuple[Reg, ...] = (
    Reg.HARDWARE_ERROR_STATUS,
    Reg.PRESENT_CURRENT,
    Reg.PRESENT_VELOCITY,
    Reg.PRESENT_POSITION,
    Reg.PRESENT_INPUT_VOLTAGE,
    Reg.PRESENT_TEMPERATURE,
)
