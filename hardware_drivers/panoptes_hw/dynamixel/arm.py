"""One arm of identical Dynamixel servos: set-up with read-back, state in one sync read, goals in one
sync write, joint limits, fault watch, slow approaches and reboot-and-resume.

The follower is a ``JointSource`` and a ``JointSink`` (torque on); the leader is read only (torque
off). Leaving the context manager, by return, Ctrl-C or any exception, turns the torque off.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from panoptes.interfaces import Clock, JointState
from panoptes.robot.description import RobotDescription
from panoptes_hw import interrupts
from panoptes_hw.dynamixel.bus import COMM_TX_FAIL, BusConfig, DynamixelBus
from panoptes_hw.dynamixel.calibration import ArmCalibration
from panoptes_hw.dynamixel.control_table import (
    STATE_REGISTERS,
    HardwareError,
    OperatingMode,
    Reg,
    get_control_table,
)
from panoptes_hw.dynamixel.errors import (
    CalibrationError,
    CommunicationError,
    DynamixelError,
    ServoFault,
    ServoFaultError,
    SetupError,
    TorqueOffError,
)
from panoptes_hw.dynamixel.latency import LatencyTimerCheck, check_latency_timer

logger = logging.getLogger(__name__)


@dataclass(kw_only=True)
class ArmConfig:
    name: str = "follower"
    port: str = ""
    baudrate: int = 4_000_000
    ids: tuple[int, ...] = tuple(range(9))
    model: str = "XC330-M288-T"
    operating_mode: OperatingMode = OperatingMode.CURRENT_BASED_POSITION
    position_p_gain: int = 600
    position_i_gain: int = 0
    position_d_gain: int = 200
    goal_current: int = 550  # raw units (XC330: 1 mA)
    return_delay_time: int = 0  # units of 2 us
    calibration: str | None = None  # path of the calibration file
    retries: int = 3
    latency_timer_ms: int = 1
    sysfs_root: str = "/sys"
    temperature_warning_c: float = 60.0  # report a servo this hot before it shuts down (limit 70)
    max_velocity: float = 6.0  # rad/s: no goal moves faster than this from the previous goal
    approach_velocity: float = 0.5  # rad/s: moves to a start pose and back after a reboot
    control_hz: float = 30.0
    reboot_timeout_s: float = 3.0

    def __post_init__(self) -> None:
        self.ids = tuple(int(i) for i in self.ids)
        self.operating_mode = OperatingMode(self.operating_mode)
        if not self.port:
            raise ValueError(f"arm {self.name!r}: port is required (a /dev/serial/by-id/... path)")
        if len(set(self.ids)) != len(self.ids) or not all(0 <= i <= 252 for i in self.ids):
            raise ValueError(f"arm {self.name!r}: ids must be unique and in 0..252, got {self.ids}")
        for gain in ("position_p_gain", "position_i_gain", "position_d_gain"):
            if not 0 <= getattr(self, gain) <= 16383:
                raise ValueError(f"arm {self.name!r}: {gain} must be in 0..16383, got {getattr(self, gain)}")
        if not 0 <= self.return_delay_time <= 254:
            raise ValueError(f"arm {self.name!r}: return_delay_time must be in 0..254, got {self.return_delay_time}")
        for v in ("max_velocity", "approach_velocity", "control_hz", "reboot_timeout_s"):
            if not getattr(self, v) > 0:
                raise ValueError(f"arm {self.name!r}: {v} must be > 0, got {getattr(self, v)}")


@dataclass(frozen=True, kw_only=True, slots=True)
class ArmState:
    """One sync read of the whole arm. Per-servo arrays are in the config's id order."""

    timestamp: float
    ticks: np.ndarray  # raw Present Position
    position: np.ndarray | None  # model radians; None without a calibration
    velocity: np.ndarray | None  # rad/s
    current: np.ndarray | None  # mA, with the joint's sign
    temperature_c: np.ndarray
    voltage_v: np.ndarray
    hardware_error: np.ndarray  # Hardware Error Status bits per servo
    faults: tuple[ServoFault, ...]
    hot: tuple[int, ...]  # servo ids at or above the temperature warning

    def joint_state(self) -> JointState:
        if self.position is None:
            raise CalibrationError("this arm has no calibration, so its angles are only raw ticks")
        return JointState(
            timestamp=self.timestamp, position=self.position, velocity=self.velocity, current=self.current
        )


class DynamixelArm:
    """A ``JointSource`` (and, with torque on, a ``JointSink``) over one Dynamixel bus."""

    def __init__(self, config: ArmConfig, robot: RobotDescription, calibration: ArmCalibration | None = None) -> None:
        if len(config.ids) != robot.n_joints:
            raise ValueError(
                f"arm {config.name!r} lists {len(config.ids)} servo ids {config.ids}, but {robot.name} has "
                f"{robot.n_joints} joints"
            )
        self.config = config
        self.joint_names = robot.joint_names
        self.limits = robot.joint_limits  # (J, 2) model radians
        self.table = get_control_table(config.model)
        self.bus = DynamixelBus(
            BusConfig(port=config.port, baudrate=config.baudrate, retries=config.retries), self.table
        )
        self.calibration = calibration
        self.latency_check: LatencyTimerCheck | None = None
        self.torque_enabled = False
        self._last_goal_ticks: np.ndarray | None = None
        self._last_command_t = 0.0
        self._block = self.table.block(STATE_REGISTERS)
        self._temperature_limit = np.full(len(config.ids), 70.0)
        self._voltage_range = np.tile([0.0, 100.0], (len(config.ids), 1))
        self._position_range = (0, self.table.ticks_per_turn - 1)
        self._voltage_warned: set[int] = set()
        self.voltage_out_of_range: tuple[tuple[int, float, float, float], ...] = ()  # (id, V, min V, max V)

    # ---- lifecycle ----------------------------------------------------------------------------
    def connect(self) -> None:
        self.bus.connect()
        try:
            self.latency_check = check_latency_timer(
                self.config.port, self.config.latency_timer_ms, self.config.sysfs_root
            )
            self._check_chain()
            self.configure()
            if self.calibration is None and self.config.calibration:
                self.calibration = ArmCalibration.load(self.config.calibration)
            if self.calibration is not None:
                self.calibration.check_matches(
                    self.config.ids, self.joint_names, self.config.model, self.config.calibration or "(given)"
                )
        except Exception:
            self.bus.disconnect()
            raise
        except BaseException:  # interrupted while setting up: the full torque-off path
            self.disconnect()
            raise

    TORQUE_OFF_ROUNDS = 3
    _LAG_TICKS = 3  # control ticks a follower trails a moving target by (see ``approach``)

    def disconnect(self) -> None:
        """Torque off on every servo, confirmed by reading Torque Enable back from each, then close
        the port. Signals that arrive meanwhile wait until the port is closed. A servo whose torque
        cannot be confirmed off raises ``TorqueOffError`` naming it (after the port is closed)."""
        if not self.bus.connected:
            return
        with interrupts.held(f"turning the torque off on arm {self.config.name!r}", deliver=False):
            try:
                still_on = self._torque_off()
            finally:
                self.torque_enabled = False
                self.bus.disconnect()
        if still_on:
            interrupts.clear_pending()  # exit non-zero for this, not as an interrupt
            ids = sorted(still_on)
            why: dict[str, list[int]] = {}
            for i in ids:
                why.setdefault(still_on[i], []).append(i)
            text = (
                f"arm {self.config.name!r}: could not confirm torque off on servos {ids} "
                f"({'; '.join(f'servos {v}: {k}' for k, v in why.items())}). "
                "SWITCH THE ARM'S POWER OFF before touching it."
            )
            raise TorqueOffError(text, servo_ids=tuple(ids))
        interrupts.deliver_pending()

    def _torque_off(self) -> dict[int, str]:
        """Turn the torque off and read it back, up to ``TORQUE_OFF_ROUNDS`` times: the servos not
        confirmed off, each with why."""
        reg = self.table[Reg.TORQUE_ENABLE]
        self.bus.reset_port()  # a transaction cut short leaves the SDK "in use" and stale replies
        left: dict[int, str] = dict.fromkeys(self.config.ids, "not read back")
        for n in range(self.TORQUE_OFF_ROUNDS):
            try:
                if n == 0:
                    self.bus.sync_write(reg, dict.fromkeys(left, 0))  # one packet: every servo at once
                else:
                    for i in list(left):
                        try:
                            self.bus.write(i, reg, 0)
                        except DynamixelError as e:
                            left[i] = str(e)
            except DynamixelError as e:
                logger.warning("arm %s: torque-off sync write failed (%s); writing servo by servo", self.config.name, e)
            for i in list(left):
                try:
                    value = self.bus.read(i, reg)
                except CommunicationError as e:
                    left[i] = "the serial port is gone" if e.result == COMM_TX_FAIL else "do not answer"
                    continue
                except DynamixelError as e:
                    left[i] = str(e)
                    continue
                if value == 0:
                    del left[i]
                else:
                    left[i] = f"Torque Enable reads {value}"
            if not left:
                return left
            self.bus.reset_port()
        return left

    def __enter__(self) -> DynamixelArm:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # ---- set-up -------------------------------------------------------------------------------
    def _check_chain(self) -> None:
        missing, wrong = [], []
        for i in self.config.ids:
            try:
                model = self.bus.ping(i)
            except CommunicationError:
                missing.append(i)
                continue
            if model != self.table.model_number:
                wrong.append(f"servo {i} is model number {model}")
        if len(missing) == len(self.config.ids):
            raise SetupError(
                f"arm {self.config.name!r}: nothing answered on {self.config.port} at {self.config.baudrate} bit/s "
                f"(pinged ids {list(self.config.ids)}). Check that the arm is powered, that its cable is in the "
                "adapter, that this port is the arm's adapter (see /dev/serial/by-id), and that the servos are "
                "set to this baud rate and these ids (ROBOTIS Dynamixel Wizard can scan for them)."
            )
        if missing or wrong:
            parts = []
            if missing:
                parts.append(f"servos {missing} do not answer ping")
            if wrong:
                parts.append(", ".join(wrong) + f", not {self.table.model} ({self.table.model_number})")
            raise SetupError(
                f"arm {self.config.name!r} on {self.config.port}: {'; '.join(parts)}. Check the daisy chain, the power, "
                f"and that the ids are {list(self.config.ids)} at {self.config.baudrate} bit/s."
            )

    def settings(self) -> list[tuple[Reg, int]]:
        c = self.config
        return [
            (Reg.RETURN_DELAY_TIME, c.return_delay_time),
            (Reg.OPERATING_MODE, int(c.operating_mode)),
            (Reg.POSITION_P_GAIN, c.position_p_gain),
            (Reg.POSITION_I_GAIN, c.position_i_gain),
            (Reg.POSITION_D_GAIN, c.position_d_gain),
            (Reg.GOAL_CURRENT, c.goal_current),
        ]

    def configure(self, ids: Sequence[int] | None = None) -> None:
        """Torque off, then write every setting and read every one back; a mismatch raises."""
        ids = list(self.config.ids if ids is None else ids)
        t = self.table
        for i in ids:
            self.bus.write(i, t[Reg.TORQUE_ENABLE], 0)
        if set(ids) == set(self.config.ids):
            self.torque_enabled = False
        wanted = [(Reg.TORQUE_ENABLE, 0), *self.settings()]
        for i in ids:
            for reg, value in wanted[1:]:
                self.bus.write(i, t[reg], value)
        mismatches = []
        for i in ids:
            for reg, value in wanted:
                got = self.bus.read(i, t[reg])
                if got != value:
                    mismatches.append(f"servo {i} {reg.value}: wrote {value}, read back {got}")
        if mismatches:
            raise SetupError(f"arm {self.config.name!r}: settings did not stick: " + "; ".join(mismatches))
        lo = max(self.bus.read(i, t[Reg.MIN_POSITION_LIMIT]) for i in ids)
        hi = min(self.bus.read(i, t[Reg.MAX_POSITION_LIMIT]) for i in ids)
        self._position_range = (lo, hi)
        for i in ids:
            k = self.config.ids.index(i)
            self._temperature_limit[k] = self.bus.read(i, t[Reg.TEMPERATURE_LIMIT])
            self._voltage_range[k] = (
                self.bus.read(i, t[Reg.MIN_VOLTAGE_LIMIT]) * t.voltage_unit_v,
                self.bus.read(i, t[Reg.MAX_VOLTAGE_LIMIT]) * t.voltage_unit_v,
            )

    # ---- reading ------------------------------------------------------------------------------
    def read_state(self) -> ArmState:
        """One sync read (Hardware Error Status through Present Temperature) of every servo."""
        start, length = self._block
        t = self.table
        ids = self.config.ids
        t0 = time.monotonic()
        readings = self.bus.sync_read(ids, start, length)
        t1 = time.monotonic()

        def column(reg: Reg) -> np.ndarray:
            return np.array([t.decode_from_block(reg, start, readings[i].data) for i in ids], dtype=np.float64)

        ticks = column(Reg.PRESENT_POSITION)
        rpm_units = column(Reg.PRESENT_VELOCITY)
        current = column(Reg.PRESENT_CURRENT) * t.current_unit_ma
        temperature = column(Reg.PRESENT_TEMPERATURE)
        voltage = column(Reg.PRESENT_INPUT_VOLTAGE) * t.voltage_unit_v
        errors = column(Reg.HARDWARE_ERROR_STATUS).astype(np.uint8)
        cal = self.calibration
        position = velocity = signed_current = None
        if cal is not None:
            position = cal.ticks_to_model(ticks)
            velocity = cal.rates_to_model(rpm_units * t.velocity_unit_rpm * 2 * math.pi / 60.0)
            signed_current = cal.rates_to_model(current)
        faults = tuple(
            ServoFault(
                servo_id=i,
                joint=self.joint_names[k],
                flags=HardwareError(int(errors[k])),
                temperature_c=float(temperature[k]),
                voltage_v=float(voltage[k]),
                temperature_limit_c=float(self._temperature_limit[k]),
                voltage_range_v=(float(self._voltage_range[k][0]), float(self._voltage_range[k][1])),
            )
            for k, i in enumerate(ids)
            if errors[k]
        )
        hot = tuple(i for k, i in enumerate(ids) if temperature[k] >= self.config.temperature_warning_c)
        self._check_voltage(voltage)
        return ArmState(
            timestamp=(t0 + t1) / 2,
            ticks=ticks,
            position=position,
            velocity=velocity,
            current=signed_current,
            temperature_c=temperature,
            voltage_v=voltage,
            hardware_error=errors,
            faults=faults,
            hot=hot,
        )

    def _check_voltage(self, voltage: np.ndarray) -> None:
        """Present Input Voltage against the Min/Max Voltage Limit read at set-up (and after each
        reboot), every cycle: the factory Shutdown setting does not latch a voltage error, so nothing
        else would say it. Once per servo per episode (``new_episode``)."""
        lo, hi = self._voltage_range[:, 0], self._voltage_range[:, 1]
        out = np.flatnonzero((voltage < lo - 1e-6) | (voltage > hi + 1e-6))
        for k in out:
            servo_id = self.config.ids[k]
            if servo_id in self._voltage_warned:
                continue
            self._voltage_warned.add(servo_id)
            logger.warning(
                "arm %s: servo %d (%s) input voltage %.1f V is outside its limits %.1f-%.1f V; check the power supply",
                self.config.name, servo_id, self.joint_names[k], voltage[k], lo[k], hi[k],
            )  # fmt: skip
        self.voltage_out_of_range = tuple(
            (self.config.ids[k], float(voltage[k]), float(lo[k]), float(hi[k])) for k in out
        )

    def new_episode(self) -> None:
        """Warnings that come once per episode may come again."""
        self._voltage_warned.clear()

    def read_joints(self) -> JointState:
        """``JointSource``: model radians. A servo with a hardware error raises ``ServoFaultError``."""
        state = self.read_state()
        if state.faults:
            raise ServoFaultError(state.faults)
        return state.joint_state()

    # ---- commanding ---------------------------------------------------------------------------
    def _require_calibration(self) -> ArmCalibration:
        if self.calibration is None:
            raise CalibrationError(
                f"arm {self.config.name!r} has no calibration; run `panoptes teleop calibrate --arm {self.config.name}`"
            )
        return self.calibration

    def enable_torque(self, ids: Sequence[int] | None = None) -> None:
        """Hold the present pose: goal := present position first, so torque-on never jumps to an old goal."""
        ids = list(self.config.ids if ids is None else ids)
        state = self.read_state()
        faults = tuple(f for f in state.faults if f.servo_id in ids)
        if faults:
            raise ServoFaultError(faults)
        t = self.table
        index = [self.config.ids.index(i) for i in ids]
        self.bus.sync_write(t[Reg.GOAL_POSITION], {i: int(state.ticks[k]) for i, k in zip(ids, index)})
        for i in ids:
            self.bus.write(i, t[Reg.TORQUE_ENABLE], 1)
        refused = [i for i in ids if self.bus.read(i, t[Reg.TORQUE_ENABLE]) != 1]
        if refused:
            raise SetupError(
                f"arm {self.config.name!r}: servos {refused} refused torque on (a latched hardware error? reboot them)"
            )
        if self._last_goal_ticks is None:
            self._last_goal_ticks = state.ticks.copy()
        self._last_goal_ticks[index] = state.ticks[index]
        self._last_command_t = time.monotonic()
        self.torque_enabled = True

    def disable_torque(self) -> None:
        t = self.table
        for i in self.config.ids:
            self.bus.write(i, t[Reg.TORQUE_ENABLE], 0)
        self.torque_enabled = False

    def clamp(self, target: np.ndarray) -> np.ndarray:
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (len(self.joint_names),):
            raise ValueError(f"joint targets must have shape ({len(self.joint_names)},), got {target.shape}")
        if not np.isfinite(target).all():
            raise ValueError(f"joint targets contain NaN or inf: {target}")
        return np.clip(target, self.limits[:, 0], self.limits[:, 1])

    def command_joints(self, target: np.ndarray) -> None:
        """``JointSink``: clamp to the joint limits, limit the step to ``max_velocity``, one sync write."""
        if not self.torque_enabled:
            raise RuntimeError(f"arm {self.config.name!r}: torque is off; enable_torque() first (followers only)")
        cal = self._require_calibration()
        ticks = cal.model_to_ticks(self.clamp(target))
        now = time.monotonic()
        dt = min(max(now - self._last_command_t, 1.0 / self.config.control_hz), 0.1)
        max_step = self.config.max_velocity * dt / self.table.radians_per_tick
        last = self._last_goal_ticks
        assert last is not None  # set by enable_torque
        ticks = last + np.clip(ticks - last, -max_step, max_step)
        ticks = np.clip(np.round(ticks), *self._position_range)
        self.bus.sync_write(self.table[Reg.GOAL_POSITION], {i: int(v) for i, v in zip(self.config.ids, ticks)})
        self._last_goal_ticks = ticks
        self._last_command_t = now

    @property
    def last_goal(self) -> np.ndarray | None:
        """The last goal sent, model radians."""
        if self._last_goal_ticks is None or self.calibration is None:
            return None
        return self.calibration.ticks_to_model(self._last_goal_ticks)

    def approach(
        self,
        target: Callable[[], np.ndarray] | np.ndarray,
        clock: Clock,
        *,
        velocity: float | None = None,
        tolerance: float = 0.03,
        timeout_s: float | None = None,
    ) -> None:
        """Move slowly from where the arm is to ``target`` (an array, or a callable for a moving
        target such as the leader), at ``velocity`` rad/s (``approach_velocity`` by default).

        It has arrived once the rate-limited goal has caught the target and every joint is within
        ``tolerance`` of it, plus, for a target that moves, what the target moved in the last
        ``_LAG_TICKS`` control ticks: a follower tracking a moving leader is always that far behind
        (one tick from reading the leader to the write, one or two for the servo's own response), so
        a fixed tolerance alone fails whenever the leader moves fast or a loaded machine stretches a
        tick. A blocked joint still times out: its gap grows without bound."""
        get = target if callable(target) else (lambda: target)
        v = velocity or self.config.approach_velocity
        period = 1.0 / self.config.control_hz
        state = self.read_state()
        if state.faults:
            raise ServoFaultError(state.faults)
        goal = state.joint_state().position.copy()
        aim = self.clamp(get())
        if timeout_s is None:
            timeout_s = float(np.max(np.abs(aim - goal))) / v + 3.0
        deadline = clock.now() + timeout_s
        t_next = clock.now()
        moved: collections.deque[np.ndarray] = collections.deque(maxlen=self._LAG_TICKS)
        while True:
            previous, aim = aim, self.clamp(get())
            moved.append(np.abs(aim - previous))
            goal = goal + np.clip(aim - goal, -v * period, v * period)
            self.command_joints(goal)
            state = self.read_state()
            if state.faults:
                raise ServoFaultError(state.faults)
            gap = np.abs(state.joint_state().position - aim)
            if np.allclose(goal, aim) and (gap < tolerance + np.sum(moved, axis=0)).all():
                return
            if clock.now() > deadline:
                k = int(np.argmax(gap))
                raise TimeoutError(
                    f"arm {self.config.name!r}: {self.joint_names[k]} is still {gap[k]:.3f} rad from its target after "
                    f"{timeout_s:.1f} s (blocked, or the goal current is too low?)"
                )
            t_next += period
            clock.sleep_until(t_next)

    # ---- recovery -----------------------------------------------------------------------------
    def reboot_and_resume(self, clock: Clock, ids: Sequence[int] | None = None) -> tuple[int, ...]:
        """Reboot the faulted servos (or ``ids``), restore and verify their settings, and hold them
        where they are now. Returns the ids rebooted. Never resumes toward a goal sent before the
        fault: after this the caller approaches its live target with ``approach``."""
        if ids is None:
            ids = [f.servo_id for f in self.read_state().faults]
        ids = list(ids)
        if not ids:
            return ()
        was_on = self.torque_enabled
        for i in ids:
            self.bus.reboot(i)
        deadline = clock.now() + self.config.reboot_timeout_s
        for i in ids:
            while True:
                try:
                    self.bus.ping(i)
                    break
                except CommunicationError:
                    if clock.now() > deadline:
                        raise SetupError(
                            f"servo {i} did not come back within {self.config.reboot_timeout_s} s of its reboot"
                        ) from None
        self.configure(ids)
        state = self.read_state()
        still = tuple(f for f in state.faults if f.servo_id in ids)
        if still:
            raise ServoFaultError(still)
        if was_on:
            self.enable_torque(ids)
        logger.info("arm %s: rebooted servos %s; holding their present positions", self.config.name, ids)
        return tuple(ids)
