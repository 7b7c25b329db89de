"""One emulated XC330 servo: a control-table memory built from the model's table (data, not code),
a first-order position response with torque on, a "hand" that moves it with torque off, and the
firmware's fault rules: Overheating above Temperature Limit, Input Voltage outside the voltage
limits, injected Overload; only the errors selected in Shutdown (63) latch in Hardware Error
Status, and they turn the torque off until a reboot; EEPROM registers are locked while the torque
is on."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from panoptes_hw.dynamixel.control_table import (
    EXTENDED_POSITION_RANGE,
    ControlTable,
    HardwareError,
    OperatingMode,
    Reg,
)
from panoptes_hw.emulator.protocol import ALERT, StatusError


@dataclass(kw_only=True)
class EmulatorConfig:
    model: str = "XC330-M288-T"
    ids: tuple[int, ...] = tuple(range(9))
    max_speed: float = 8.0  # rad/s, about the XC330-M288's no-load speed at 5 V
    response: float = 25.0  # 1/s, first-order tracking rate of the position loop
    reboot_time_s: float = 0.05  # the servo does not answer while it restarts
    temperature_c: float = 32.0
    input_voltage_v: float = 5.0

    def __post_init__(self) -> None:
        self.ids = tuple(int(i) for i in self.ids)
        if len(set(self.ids)) != len(self.ids) or not all(0 <= i <= 252 for i in self.ids):
            raise ValueError(f"emulator ids must be unique and in 0..252, got {self.ids}")


class EmulatedServo:
    def __init__(self, servo_id: int, table: ControlTable, cfg: EmulatorConfig, position_ticks: float) -> None:
        self.table = table
        self.cfg = cfg
        self.mem = bytearray(table.size)
        self.id = servo_id
        self._reset_memory(eeprom=True)
        self._set(Reg.ID, servo_id)
        self.position = float(position_ticks)
        self.hand_position: float | None = None  # where a hand holds a torque-off servo; None: it stays put
        self.velocity = 0.0  # ticks/s
        self.temperature = cfg.temperature_c
        self.voltage = cfg.input_voltage_v
        self.overload = False
        self.hardware_error = 0
        self.busy_until = 0.0  # rebooting
        self.pending: tuple[int, bytes] | None = None  # REG_WRITE
        # When set, drive(servo) -> current (mA) sets position (ticks), velocity (ticks/s) and
        # temperature from an outside model instead of this servo's own response.
        self.drive = None
        self._t_last = time.monotonic()
        self._t_boot = self._t_last

    # ---- memory ------------------------------------------------------------------------------
    def _reset_memory(self, eeprom: bool) -> None:
        for r in self.table.registers.values():
            if eeprom or not r.eeprom:
                self.mem[r.address : r.address + r.size] = r.encode(r.initial)

    def _get(self, reg: Reg) -> int:
        r = self.table[reg]
        return r.decode(self.mem[r.address : r.address + r.size])

    def _set(self, reg: Reg, value: int) -> None:
        r = self.table[reg]
        self.mem[r.address : r.address + r.size] = r.encode(int(value))

    @property
    def torque_on(self) -> bool:
        return self._get(Reg.TORQUE_ENABLE) == 1

    # ---- physics and firmware checks ---------------------------------------------------------
    def advance(self, now: float) -> None:
        dt = max(0.0, now - self._t_last)
        self._t_last = now
        t = self.table
        detected = HardwareError(0)
        if self.temperature > self._get(Reg.TEMPERATURE_LIMIT):
            detected |= HardwareError.OVERHEATING
        volts = self.voltage / t.voltage_unit_v
        if not self._get(Reg.MIN_VOLTAGE_LIMIT) <= volts <= self._get(Reg.MAX_VOLTAGE_LIMIT):
            detected |= HardwareError.INPUT_VOLTAGE
        if self.overload:
            detected |= HardwareError.OVERLOAD
        # Only the errors selected in Shutdown (63) latch in Hardware Error Status and turn the torque
        # off: with the factory value 52 a supply outside the voltage limits sets no bit at all.
        self.hardware_error |= detected & self._get(Reg.SHUTDOWN)
        if self.hardware_error:
            self._set(Reg.TORQUE_ENABLE, 0)
        old = self.position
        if self.drive is not None:  # an outside model moves the servo (the simulated twin)
            current = self.drive(self)
            old = self.position - self.velocity * dt  # the model gives the velocity itself
        elif self.torque_on:
            goal = float(self._get(Reg.GOAL_POSITION))
            step = (goal - self.position) * (1.0 - math.exp(-self.cfg.response * dt))
            vmax = self.cfg.max_speed / t.radians_per_tick * dt
            self.position += max(-vmax, min(vmax, step))
            error = goal - self.position
            limit = abs(self._get(Reg.GOAL_CURRENT))
            current = max(-limit, min(limit, 2.0 * error))
        else:
            if self.hand_position is not None:
                self.position = self.hand_position
            current = 0.0
        self.velocity = (self.position - old) / dt if dt > 1e-6 else self.velocity
        rpm = self.velocity / t.ticks_per_turn * 60.0
        self._set(Reg.PRESENT_POSITION, round(self.position))
        self._set(Reg.PRESENT_VELOCITY, round(rpm / t.velocity_unit_rpm))
        self._set(Reg.PRESENT_CURRENT, round(current / t.current_unit_ma))
        self._set(Reg.PRESENT_TEMPERATURE, round(self.temperature))
        self._set(Reg.PRESENT_INPUT_VOLTAGE, round(volts))
        self._set(Reg.HARDWARE_ERROR_STATUS, self.hardware_error)
        self._set(Reg.REALTIME_TICK, int((now - self._t_boot) * 1000) % 32768)
        self._set(Reg.MOVING, int(abs(self.velocity) > self._get(Reg.MOVING_THRESHOLD)))

    def reboot(self, now: float) -> None:
        self._reset_memory(eeprom=False)  # RAM back to initial values: torque off, goal at its default
        self.hardware_error = 0
        self.overload = False
        self.pending = None
        self.busy_until = now + self.cfg.reboot_time_s
        self._t_boot = now

    # ---- instructions -------------------------------------------------------------------------
    def error_byte(self, error: int = 0) -> int:
        return error | (ALERT if self.hardware_error else 0)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if length <= 0 or address + length > len(self.mem):
            return StatusError.DATA_LENGTH, b""
        return StatusError.NONE, bytes(self.mem[address : address + length])

    def _goal_position_ok(self, value: int) -> bool:
        """Position mode: within the position limits; extended and current-based: +-256 turns."""
        mode = self._get(Reg.OPERATING_MODE)
        if mode in (OperatingMode.EXTENDED_POSITION, OperatingMode.CURRENT_BASED_POSITION):
            return abs(value) <= EXTENDED_POSITION_RANGE
        return self._get(Reg.MIN_POSITION_LIMIT) <= value <= self._get(Reg.MAX_POSITION_LIMIT)

    def write(self, address: int, data: bytes) -> int:
        regs = self.table.registers_in(address, len(data))
        if not regs or regs[0].address != address or regs[-1].address + regs[-1].size != address + len(data):
            return StatusError.DATA_LENGTH
        values = []
        for r in regs:
            raw = data[r.address - address : r.address - address + r.size]
            value = r.decode(raw)
            if r.access.value == "R" or (r.eeprom and self.torque_on):
                return StatusError.ACCESS
            if not r.check(value):
                return StatusError.DATA_RANGE
            if r.bound is not None and abs(value) > self._get(r.bound):
                return StatusError.DATA_LIMIT
            if r.name is Reg.GOAL_POSITION and not self._goal_position_ok(value):
                return StatusError.DATA_LIMIT
            values.append((r, value))
        for r, value in values:
            if r.name is Reg.TORQUE_ENABLE and value == 1 and self.hardware_error & self._get(Reg.SHUTDOWN):
                continue  # in shutdown: torque stays off until a reboot
            self.mem[r.address : r.address + r.size] = r.encode(value)
            if r.name is Reg.ID:
                self.id = value
        return StatusError.NONE
