"""A software Dynamixel Protocol 2.0 servo chain on a pseudo-terminal.

The chain opens a pty and serves instruction packets from its master side; dynamixel-sdk opens the
slave side as an ordinary serial port, so every test drives the real SDK with real bytes. The
servos themselves (memory, motion, firmware fault rules) are in ``servo.py``.

Handled instructions: ping (unicast and broadcast), read, write, reg write/action, reboot, sync
read, sync write, bulk read, bulk write. Faults to inject: dropped status packets (timeouts),
corrupted CRCs, overheating, input-voltage errors, overload, and a servo that stops answering.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from panoptes_hw.dynamixel.control_table import Reg, get_control_table
from panoptes_hw.emulator.protocol import BROADCAST_ID, Instruction, Packet, PacketParser, StatusError, encode_status
from panoptes_hw.emulator.servo import EmulatedServo, EmulatorConfig


@dataclass
class _Budget:
    """Inject into the next ``count`` status packets (of one servo, or of any when None)."""

    count: int = 0
    servo_id: int | None = None

    def take(self, servo_id: int) -> bool:
        if self.count > 0 and (self.servo_id is None or self.servo_id == servo_id):
            self.count -= 1
            return True
        return False


@dataclass
class TrafficLog:
    instructions: Counter = field(default_factory=Counter)  # instruction byte -> count
    goal_writes: list[tuple[float, int, int]] = field(default_factory=list)  # (time, id, ticks)
    dropped: int = 0
    corrupted: int = 0
    reboots: list[tuple[float, int]] = field(default_factory=list)


class ServoChain:
    """A chain of emulated servos served on a pseudo-terminal. ``port`` is the serial device name
    to give dynamixel-sdk. Use as a context manager, or ``start()`` / ``stop()``."""

    def __init__(self, config: EmulatorConfig | None = None, positions: Sequence[float] | None = None) -> None:
        self.config = config or EmulatorConfig()
        self.table = get_control_table(self.config.model)
        ticks = positions if positions is not None else [self.table.ticks_per_turn / 2] * len(self.config.ids)
        if len(ticks) != len(self.config.ids):
            raise ValueError(f"positions has {len(ticks)} entries for {len(self.config.ids)} servos")
        self._servos = [EmulatedServo(i, self.table, self.config, p) for i, p in zip(self.config.ids, ticks)]
        self._lock = threading.RLock()
        self._parser = PacketParser()
        self._silent: set[int] = set()
        self._drop = _Budget()
        self._corrupt = _Budget()
        self.hand_motion: Callable[[float], Sequence[float]] | None = None  # t -> ticks for every servo
        # Called with each instruction packet before it is handled; returns seconds to wait before
        # handling it (the host is then inside that transaction, waiting for the replies), or None.
        self.on_instruction: Callable[[Packet], float | None] | None = None
        self.log = TrafficLog()
        self._master = self._slave = -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._busy = threading.Event()
        self.port = ""

    # ---- lifecycle ----------------------------------------------------------------------------
    def start(self) -> str:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no newline translation: bytes pass untouched
        self.port = os.ttyname(self._slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="dynamixel-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    def __enter__(self) -> ServoChain:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- fault injection and inspection -------------------------------------------------------
    def servo(self, servo_id: int) -> EmulatedServo:
        for s in self._servos:
            if s.id == servo_id:
                return s
        raise KeyError(f"no emulated servo with id {servo_id}; ids: {[s.id for s in self._servos]}")

    def drop_replies(self, count: int, servo_id: int | None = None) -> None:
        """The next ``count`` status packets are not sent: the host sees a timeout."""
        with self._lock:
            self._drop = _Budget(count, servo_id)

    def corrupt_replies(self, count: int, servo_id: int | None = None) -> None:
        """The next ``count`` status packets carry a wrong CRC."""
        with self._lock:
            self._corrupt = _Budget(count, servo_id)

    def silence(self, servo_id: int, silent: bool = True) -> None:
        """A servo that stops answering (a loose cable, a dead board)."""
        with self._lock:
            (self._silent.add if silent else self._silent.discard)(servo_id)

    def set_temperature(self, servo_id: int, celsius: float) -> None:
        with self._lock:
            self.servo(servo_id).temperature = float(celsius)

    def set_input_voltage(self, servo_id: int, volts: float) -> None:
        with self._lock:
            self.servo(servo_id).voltage = float(volts)

    def set_overload(self, servo_id: int) -> None:
        with self._lock:
            self.servo(servo_id).overload = True

    def set_hand_positions(self, ticks: Iterable[float]) -> None:
        """Where a person holds the (torque-off) servos, in ticks, one per servo in id order."""
        with self._lock:
            for s, p in zip(self._servos, ticks, strict=True):
                s.hand_position = float(p)

    def positions(self) -> list[float]:
        self.settle()
        with self._lock:
            self._advance(time.monotonic())
            return [s.position for s in self._servos]

    def settle(self, timeout_s: float = 1.0) -> None:
        """Wait until every byte the host has written is handled (sync writes have no reply)."""
        deadline = time.monotonic() + timeout_s
        while self._master >= 0 and time.monotonic() < deadline:
            pending, _, _ = select.select([self._master], [], [], 0)
            if not pending and not self._busy.is_set():
                return
            time.sleep(0.0005)
        if self._master >= 0:
            raise TimeoutError("the emulator did not catch up with the host")

    def read_register(self, servo_id: int, reg: Reg) -> int:
        """A register's value as the servo holds it now (after the host's last packets)."""
        self.settle()
        with self._lock:
            self._advance(time.monotonic())
            return self.servo(servo_id)._get(reg)

    # ---- serving ------------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                if not ready:
                    continue
                self._busy.set()
                data = os.read(self._master, 4096)
            except OSError:
                return  # the pty closed
            try:
                for packet in self._parser.feed(data):
                    self._handle(packet)
            finally:
                self._busy.clear()

    def _advance(self, now: float) -> None:
        if self.hand_motion is not None:
            for s, p in zip(self._servos, self.hand_motion(now)):
                s.hand_position = float(p)
        for s in self._servos:
            s.advance(now)

    def _answering(self, now: float, servo_id: int) -> EmulatedServo | None:
        for s in self._servos:
            if s.id == servo_id:
                return None if servo_id in self._silent or now < s.busy_until else s
        return None

    def _reply(self, servo: EmulatedServo, error: int, params: bytes = b"") -> None:
        if self._drop.take(servo.id):
            self.log.dropped += 1
            return
        corrupt = self._corrupt.take(servo.id)
        self.log.corrupted += int(corrupt)
        delay = servo._get(Reg.RETURN_DELAY_TIME) * 2e-6
        if delay > 0:
            time.sleep(delay)
        if servo._get(Reg.STATUS_RETURN_LEVEL) == 0 and error == 0:
            return
        try:
            os.write(self._master, encode_status(servo.id, servo.error_byte(error), params, corrupt))
        except OSError:
            pass  # the host closed the port

    def _handle(self, pkt: Packet) -> None:
        hook = self.on_instruction
        if hook is not None:
            stall = hook(pkt)
            if stall:
                time.sleep(stall)
        with self._lock:
            now = time.monotonic()
            self._advance(now)
            self.log.instructions[pkt.instruction] += 1
            unicast = self._answering(now, pkt.servo_id) if pkt.servo_id != BROADCAST_ID else None
            if not pkt.crc_ok:
                if unicast is not None:
                    self._reply(unicast, StatusError.CRC)
                return
            handler = self._HANDLERS.get(pkt.instruction)
            if handler is None:
                if unicast is not None:
                    self._reply(unicast, StatusError.INSTRUCTION)
                return
            handler(self, pkt, unicast, now)

    def _targets(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> list[EmulatedServo]:
        if pkt.servo_id == BROADCAST_ID:
            return [s for s in self._servos if self._answering(now, s.id) is not None]
        return [unicast] if unicast is not None else []

    def _on_ping(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        for s in self._targets(pkt, unicast, now):
            model = s._get(Reg.MODEL_NUMBER)
            self._reply(s, 0, bytes([model & 0xFF, model >> 8, s._get(Reg.FIRMWARE_VERSION)]))

    def _on_read(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        if unicast is None or len(pkt.params) != 4:
            return
        address, length = _u16(pkt.params, 0), _u16(pkt.params, 2)
        error, data = unicast.read(address, length)
        self._reply(unicast, error, data)

    def _write(self, servo: EmulatedServo, address: int, data: bytes, now: float) -> int:
        error = servo.write(address, data)
        goal = self.table[Reg.GOAL_POSITION]
        if error == 0 and address <= goal.address < address + len(data):
            off = goal.address - address
            self.log.goal_writes.append((now, servo.id, goal.decode(data[off : off + goal.size])))
        return error

    def _on_write(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        if len(pkt.params) < 3:
            if unicast is not None:
                self._reply(unicast, StatusError.DATA_LENGTH)
            return
        address, data = _u16(pkt.params, 0), pkt.params[2:]
        for s in self._targets(pkt, unicast, now):
            error = self._write(s, address, data, now)
            if pkt.servo_id != BROADCAST_ID:
                self._reply(s, error)

    def _on_reg_write(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        for s in self._targets(pkt, unicast, now):
            s.pending = (_u16(pkt.params, 0), pkt.params[2:])
            s._set(Reg.REGISTERED_INSTRUCTION, 1)
            if pkt.servo_id != BROADCAST_ID:
                self._reply(s, 0)

    def _on_action(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        for s in self._targets(pkt, unicast, now):
            if s.pending is not None:
                self._write(s, *s.pending, now)
                s.pending = None
                s._set(Reg.REGISTERED_INSTRUCTION, 0)
            if pkt.servo_id != BROADCAST_ID:
                self._reply(s, 0)

    def _on_reboot(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        for s in self._targets(pkt, unicast, now):
            if pkt.servo_id != BROADCAST_ID:
                self._reply(s, 0)
            s.reboot(now)
            self.log.reboots.append((now, s.id))

    def _on_sync_read(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        address, length = _u16(pkt.params, 0), _u16(pkt.params, 2)
        for servo_id in pkt.params[4:]:
            s = self._answering(now, servo_id)
            if s is not None:
                error, data = s.read(address, length)
                self._reply(s, error, data)

    def _on_sync_write(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        address, length = _u16(pkt.params, 0), _u16(pkt.params, 2)
        body = pkt.params[4:]
        for i in range(0, len(body) - length, length + 1):
            s = self._answering(now, body[i])
            if s is not None:
                self._write(s, address, body[i + 1 : i + 1 + length], now)

    def _on_bulk_read(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        body = pkt.params
        for i in range(0, len(body) - 4, 5):
            s = self._answering(now, body[i])
            if s is not None:
                error, data = s.read(_u16(body, i + 1), _u16(body, i + 3))
                self._reply(s, error, data)

    def _on_bulk_write(self, pkt: Packet, unicast: EmulatedServo | None, now: float) -> None:
        body, i = pkt.params, 0
        while i + 5 <= len(body):
            servo_id, address, length = body[i], _u16(body, i + 1), _u16(body, i + 3)
            s = self._answering(now, servo_id)
            if s is not None:
                self._write(s, address, body[i + 5 : i + 5 + length], now)
            i += 5 + length

    _HANDLERS: dict[int, Callable] = {
        Instruction.PING: _on_ping,
        Instruction.READ: _on_read,
        Instruction.WRITE: _on_write,
        Instruction.REG_WRITE: _on_reg_write,
        Instruction.ACTION: _on_action,
        Instruction.REBOOT: _on_reboot,
        Instruction.SYNC_READ: _on_sync_read,
        Instruction.SYNC_WRITE: _on_sync_write,
        Instruction.BULK_READ: _on_bulk_read,
        Instruction.BULK_WRITE: _on_bulk_write,
    }


def _u16(b: bytes, i: int) -> int:
    return b[i] | (b[i + 1] << 8)
