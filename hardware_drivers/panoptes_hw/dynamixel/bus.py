"""One Dynamixel Protocol 2.0 bus (one U2D2 / FTDI adapter) through dynamixel-sdk.

Every transaction is retried a bounded number of times on timeouts and CRC errors, then raises a
``CommunicationError`` that names the servos and the SDK's result. A servo that answers with an
instruction error (access, range...) raises ``StatusPacketError`` at once: retrying cannot fix it.
The Alert bit of each status packet (a hardware error is latched) is passed up, never swallowed.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from panoptes_hw import interrupts
from panoptes_hw.deps import require
from panoptes_hw.dynamixel.control_table import ControlTable, Register
from panoptes_hw.dynamixel.errors import CommunicationError, StatusPacketError

T = TypeVar("T")

# dynamixel-sdk result codes (robotis_def), restated so this module imports without the SDK.
COMM_SUCCESS = 0
COMM_PORT_BUSY = -1000
COMM_TX_FAIL = -1001
COMM_RX_FAIL = -1002
COMM_RX_TIMEOUT = -3001
COMM_RX_CORRUPT = -3002
RETRYABLE = frozenset({COMM_TX_FAIL, COMM_RX_FAIL, COMM_RX_TIMEOUT, COMM_RX_CORRUPT})
ALERT_BIT = 0x80
STATUS_CRC_ERROR = 3  # the servo saw a corrupted instruction: worth another try

try:  # what pyserial lets through when the device disappears: SerialException (an OSError) or termios'
    import termios

    PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error)
except ImportError:  # pragma: no cover - not POSIX
    PORT_ERRORS = (OSError,)

SDK_BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1_000_000,
                  1_152_000, 2_000_000, 2_500_000, 3_000_000, 3_500_000, 4_000_000)  # fmt: skip

_STATUS_ERRORS = {
    1: "result fail (the instruction could not be processed)",
    2: "instruction error",
    3: "CRC error in the instruction",
    4: "data range error (value out of range)",
    5: "data length error",
    6: "data limit error (value past a limit register)",
    7: "access error (read-only register, or an EEPROM register written with torque on)",
}


@dataclass(kw_only=True)
class BusConfig:
    port: str
    baudrate: int = 4_000_000
    retries: int = 3  # further tries after the first, on timeouts and CRC errors

    def __post_init__(self) -> None:
        if self.baudrate not in SDK_BAUD_RATES:
            raise ValueError(f"baudrate {self.baudrate} is not one dynamixel-sdk can set; use one of {SDK_BAUD_RATES}")
        if not 0 <= self.retries <= 20:
            raise ValueError(f"retries must be in 0..20, got {self.retries}")


@dataclass
class BusStats:
    transactions: int = 0
    retries: int = 0
    failures: int = 0
    sync_read_s: list[float] = field(default_factory=list)  # round-trip times, newest last (bounded)

    def note_sync_read(self, seconds: float) -> None:
        self.sync_read_s.append(seconds)
        if len(self.sync_read_s) > 2000:
            del self.sync_read_s[:1000]


@dataclass(frozen=True, slots=True)
class BlockReading:
    """One servo's part of a sync read: the raw block and its status packet's error byte."""

    data: bytes
    error: int


def available_serial_ports() -> list[str]:
    """Stable names first (/dev/serial/by-id), then raw USB serial devices."""
    found = sorted(str(p) for p in Path("/dev/serial/by-id").glob("*")) if Path("/dev/serial/by-id").is_dir() else []
    return found + sorted(str(p) for p in Path("/dev").glob("ttyUSB*"))


class DynamixelBus:
    def __init__(self, config: BusConfig, table: ControlTable) -> None:
        self.config = config
        self.table = table
        self.stats = BusStats()
        self._sdk: Any = None
        self._port: Any = None
        self._ph: Any = None
        self._lock = threading.RLock()
        self._sync_reads: dict[tuple, Any] = {}
        self._dirty = False  # a transaction was cut short: stale bytes may still arrive

    # ---- lifecycle ----------------------------------------------------------------------------
    def connect(self) -> None:
        sdk = require("dynamixel_sdk", "the Dynamixel driver")
        port = self.config.port
        if not os.path.exists(port):
            ports = available_serial_ports()
            raise FileNotFoundError(
                f"serial port {port} does not exist. Serial ports present: {ports or 'none'}. "
                "Plug in the U2D2, and name it by /dev/serial/by-id in the config (see hardware_drivers/README.md)."
            )
        handler = sdk.PortHandler(port)
        try:
            opened = handler.openPort()
        except Exception as e:  # pyserial raises SerialException for permission problems
            raise ConnectionError(
                f"could not open {port}: {e}. If it is a permission error, add yourself to the 'dialout' group."
            ) from e
        if not opened:
            raise ConnectionError(f"dynamixel-sdk could not open {port}")
        if not handler.setBaudRate(self.config.baudrate):
            handler.closePort()
            raise ConnectionError(f"could not set {port} to {self.config.baudrate} bit/s")
        self._sdk, self._port, self._ph = sdk, handler, sdk.PacketHandler(2.0)

    def reset_port(self) -> None:
        """Undo what a transaction cut short (by an exception or a signal) leaves behind: the SDK's
        "port in use" flag and replies still arriving. Then the next packet starts clean."""
        port = self._port
        if port is None:
            return
        port.is_using = False
        try:
            quiet_since = deadline = time.monotonic()
            deadline += 0.05
            while (now := time.monotonic()) < deadline:
                n = port.getBytesAvailable()
                if n:
                    port.readPort(n)
                    quiet_since = now
                elif now - quiet_since > 0.003:  # 3 ms without a byte: the replies are over
                    break
                else:
                    time.sleep(0.0005)
            port.clearPort()
        except PORT_ERRORS:
            pass  # the adapter is gone; the next transaction says so
        self._dirty = False

    def disconnect(self) -> None:
        try:
            if self._port is not None:
                self._port.closePort()
        except PORT_ERRORS:
            pass  # already gone (unplugged)
        self._port = self._ph = None
        self._sync_reads.clear()

    @property
    def connected(self) -> bool:
        return self._port is not None

    def __enter__(self) -> DynamixelBus:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # ---- retries ------------------------------------------------------------------------------
    def _require(self) -> None:
        if self._port is None:
            raise RuntimeError(f"bus {self.config.port} is not connected; call connect() first")

    def _transact(self, what: str, ids: Sequence[int], attempt: Callable[[], tuple[int, T, int | None]]) -> T:
        """Run ``attempt`` (-> (sdk result, value, id that failed or None)) with bounded retries."""
        self._require()
        with interrupts.held(what), self._lock:
            if self._dirty:
                self.reset_port()
            try:
                return self._attempts(what, ids, attempt)
            except BaseException:  # KeyboardInterrupt included: never leave the port "in use"
                if self._port is not None:
                    self._port.is_using = False
                self._dirty = True
                raise

    def _attempts(self, what: str, ids: Sequence[int], attempt: Callable[[], tuple[int, T, int | None]]) -> T:
        tries = 1 + self.config.retries
        result, culprit = COMM_SUCCESS, None
        for n in range(tries):
            self.stats.transactions += 1
            try:
                result, value, culprit = attempt()
            except PORT_ERRORS as e:  # the adapter is gone
                self.stats.failures += 1
                raise CommunicationError(
                    f"{what} on {self.config.port} failed: the serial port is gone ({e}). Is the U2D2 unplugged?",
                    servo_ids=tuple(ids),
                    result=COMM_TX_FAIL,
                    attempts=n + 1,
                ) from e
            if result == COMM_SUCCESS:
                return value
            if result not in RETRYABLE:
                break
            if n + 1 < tries:
                self.stats.retries += 1
                # A reply that missed its deadline may still come: let it pass, or the retry would
                # take it for its own answer and every later read would be off by one.
                self.reset_port()
        self.stats.failures += 1
        text = self._ph.getTxRxResult(result) if self._ph is not None else str(result)
        who = f"servo {culprit}" if culprit is not None else f"servos {list(ids)}"
        advice = "Check that servo's cable, power and ID, and the baud rate."
        if len(ids) > 1 and culprit == ids[0] and result == COMM_RX_TIMEOUT:
            # in a sync read the servos answer in id order: a silent first servo is as often the whole
            # chain gone quiet (power, cable) as that one servo, and this read cannot tell which
            advice = (
                f"Servo {culprit} answers first, so this cannot tell whether the others would have. If the "
                "whole arm went quiet, check its power supply, the adapter's cable and the baud rate; if "
                f"only servo {culprit} (`panoptes hw bench` pings each), its cable and ID."
            )
        raise CommunicationError(
            f"{what} on {self.config.port} failed after {n + 1} attempt(s): {text} (result {result}, at {who}). "
            + advice,
            servo_ids=tuple(ids) if culprit is None else (culprit,),
            result=result,
            attempts=n + 1,
        )

    def _check_status(self, servo_id: int, error: int, what: str) -> None:
        code = error & ~ALERT_BIT
        if code:
            raise StatusPacketError(
                f"servo {servo_id} refused {what}: {_STATUS_ERRORS.get(code, f'error {code}')}",
                servo_id=servo_id,
                error=code,
            )

    def _with_status(self, servo_id: int, what: str, attempt: Callable[[], tuple[int, T, int]]) -> tuple[T, int]:
        """A unicast transaction: retry on transport errors and on the servo's own CRC error."""

        def wrapped() -> tuple[int, tuple[T, int], int | None]:
            result, value, error = attempt()
            if result == COMM_SUCCESS and (error & ~ALERT_BIT) == STATUS_CRC_ERROR:
                return COMM_RX_CORRUPT, (value, error), servo_id
            return result, (value, error), servo_id

        value, error = self._transact(what, (servo_id,), wrapped)
        self._check_status(servo_id, error, what)
        return value, error

    # ---- transactions -------------------------------------------------------------------------
    def ping(self, servo_id: int) -> int:
        """The servo's model number."""

        def attempt():
            model, result, error = self._ph.ping(self._port, servo_id)
            return result, model, error

        model, _ = self._with_status(servo_id, "ping", attempt)
        return int(model)

    def read(self, servo_id: int, register: Register) -> int:
        def attempt():
            data, result, error = self._ph.readTxRx(self._port, servo_id, register.address, register.size)
            return result, data, error

        data, _ = self._with_status(servo_id, f"reading {register.name.value}", attempt)
        return register.decode(data)

    def write(self, servo_id: int, register: Register, value: int) -> int:
        """Write one register; returns the status error byte (its Alert bit may be set)."""
        raw = list(register.encode(value))

        def attempt():
            result, error = self._ph.writeTxRx(self._port, servo_id, register.address, register.size, raw)
            return result, None, error

        _, error = self._with_status(servo_id, f"writing {register.name.value}={value}", attempt)
        return error

    def reboot(self, servo_id: int) -> None:
        def attempt():
            result, error = self._ph.reboot(self._port, servo_id)
            return result, None, error

        self._with_status(servo_id, "reboot", attempt)

    def sync_read(self, ids: Sequence[int], start: int, length: int) -> dict[int, BlockReading]:
        """One group sync read of [start, start + length) from every servo, in one transaction.

        The SDK's GroupSyncRead sends the instruction; the status packets are collected here so each
        servo's error byte (and its Alert bit) survives."""
        key = (tuple(ids), start, length)
        group = self._sync_reads.get(key)
        if group is None:
            self._require()
            group = self._sdk.GroupSyncRead(self._port, self._ph, start, length)
            for i in ids:
                group.addParam(i)
            self._sync_reads[key] = group

        def attempt():
            t0 = time.perf_counter()
            result = group.txPacket()
            if result != COMM_SUCCESS:
                return result, None, None
            out: dict[int, BlockReading] = {}
            for i in ids:
                data, result, error = self._ph.readRx(self._port, i, length)
                if result != COMM_SUCCESS:
                    return result, None, i
                if (error & ~ALERT_BIT) == STATUS_CRC_ERROR:
                    return COMM_RX_CORRUPT, None, i
                out[i] = BlockReading(bytes(data), error)
            self.stats.note_sync_read(time.perf_counter() - t0)
            return COMM_SUCCESS, out, None

        readings = self._transact(f"sync read of {length} bytes at {start}", ids, attempt)
        for i, r in readings.items():
            self._check_status(i, r.error, f"sync read at {start}")
        return readings

    def sync_write(self, register: Register, values: Mapping[int, int]) -> None:
        """One group sync write of ``register`` to every servo in ``values``. Broadcast: no replies."""
        self._require()
        group = self._sdk.GroupSyncWrite(self._port, self._ph, register.address, register.size)
        for i, v in values.items():
            group.addParam(i, list(register.encode(v)))

        def attempt():
            return group.txPacket(), None, None

        self._transact(f"sync write of {register.name.value}", list(values), attempt)
