"""The software servo chain answers dynamixel-sdk, through its serial port API, with real bytes."""

from __future__ import annotations

import time

import pytest

from panoptes_hw.dynamixel.control_table import HardwareError, Reg, get_control_table
from panoptes_hw.emulator.protocol import Instruction

sdk = pytest.importorskip("dynamixel_sdk")
TABLE = get_control_table("XC330-M288-T")


@pytest.fixture
def port(chain):
    p = sdk.PortHandler(chain.port)
    assert p.openPort() and p.setBaudRate(4_000_000)
    yield p
    p.closePort()


@pytest.fixture
def ph():
    return sdk.PacketHandler(2.0)


def test_ping_read_write(chain, port, ph):
    model, result, error = ph.ping(port, 4)
    assert (model, result, error) == (1240, sdk.COMM_SUCCESS, 0)
    value, result, _ = ph.read1ByteTxRx(port, 4, TABLE[Reg.RETURN_DELAY_TIME].address)
    assert (value, result) == (250, sdk.COMM_SUCCESS)
    result, error = ph.write1ByteTxRx(port, 4, TABLE[Reg.RETURN_DELAY_TIME].address, 0)
    assert (result, error) == (sdk.COMM_SUCCESS, 0)
    assert chain.read_register(4, Reg.RETURN_DELAY_TIME) == 0
    _, result, _ = ph.ping(port, 42)  # nobody has id 42
    assert result == sdk.COMM_RX_TIMEOUT


def test_broadcast_ping_lists_every_servo(port, ph):
    found, result = ph.broadcastPing(port)
    assert result == sdk.COMM_SUCCESS and sorted(found) == list(range(9))


def test_access_errors_like_the_firmware(chain, port, ph):
    torque = TABLE[Reg.TORQUE_ENABLE].address
    mode = TABLE[Reg.OPERATING_MODE].address
    assert ph.write1ByteTxRx(port, 2, torque, 1) == (sdk.COMM_SUCCESS, 0)
    # EEPROM is locked while the torque is on
    result, error = ph.write1ByteTxRx(port, 2, mode, 5)
    assert result == sdk.COMM_SUCCESS and error == 7
    # read-only register
    result, error = ph.write4ByteTxRx(port, 2, TABLE[Reg.PRESENT_POSITION].address, 5)
    assert error == 7
    # out-of-range value
    assert ph.write1ByteTxRx(port, 2, torque, 0) == (sdk.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, mode, 2)[1] == 4


def txrx(group, tries: int = 3) -> int:
    """A loaded 2-core machine can starve the emulator past the SDK's packet timeout; retry a few
    times, as the driver's bus does (a real protocol error still fails every try)."""
    for _ in range(tries):
        result = group.txRxPacket()
        if result != sdk.COMM_RX_TIMEOUT:
            return result
    return result


def test_sync_read_sync_write_bulk_read(chain, port, ph):
    goal = TABLE[Reg.GOAL_POSITION]
    writer = sdk.GroupSyncWrite(port, ph, goal.address, goal.size)
    for i in range(9):
        writer.addParam(i, list((1000 + i).to_bytes(4, "little")))
    assert writer.txPacket() == sdk.COMM_SUCCESS
    reader = sdk.GroupSyncRead(port, ph, goal.address, goal.size)
    for i in range(9):
        reader.addParam(i)
    assert txrx(reader) == sdk.COMM_SUCCESS
    assert [reader.getData(i, goal.address, 4) for i in range(9)] == [1000 + i for i in range(9)]
    bulk = sdk.GroupBulkRead(port, ph)
    temp = TABLE[Reg.PRESENT_TEMPERATURE]
    assert bulk.addParam(1, goal.address, 4) and bulk.addParam(2, temp.address, 1)
    assert txrx(bulk) == sdk.COMM_SUCCESS
    assert bulk.getData(1, goal.address, 4) == 1001 and bulk.getData(2, temp.address, 1) == 32


def test_overheating_sets_alert_and_shuts_down_until_reboot(chain, port, ph):
    torque = TABLE[Reg.TORQUE_ENABLE].address
    ph.write1ByteTxRx(port, 6, torque, 1)
    chain.set_temperature(6, 74)
    value, result, error = ph.read1ByteTxRx(port, 6, TABLE[Reg.HARDWARE_ERROR_STATUS].address)
    assert value == HardwareError.OVERHEATING and error & 0x80
    assert chain.read_register(6, Reg.TORQUE_ENABLE) == 0  # Shutdown has the overheating bit
    ph.write1ByteTxRx(port, 6, torque, 1)
    assert chain.read_register(6, Reg.TORQUE_ENABLE) == 0  # refused while latched
    chain.set_temperature(6, 40)
    result, error = ph.reboot(port, 6)
    assert result == sdk.COMM_SUCCESS and error & 0x80  # answered before it restarts
    assert chain.log.instructions[Instruction.REBOOT] == 1
    time.sleep(chain.config.reboot_time_s + 0.01)
    value, result, error = ph.read1ByteTxRx(port, 6, TABLE[Reg.HARDWARE_ERROR_STATUS].address)
    assert (value, result, error) == (0, sdk.COMM_SUCCESS, 0)


def ping_after_fault(ph, port, servo: int, tries: int = 3) -> int:
    """A ping right after an injected fault; a starved emulator may miss the SDK's short timeout once."""
    for _ in range(tries):
        result = ph.ping(port, servo)[1]
        if result != sdk.COMM_RX_TIMEOUT:
            return result
    return result


def test_injected_timeouts_crc_errors_and_silence(chain, port, ph):
    chain.drop_replies(1)
    assert ph.ping(port, 0)[1] == sdk.COMM_RX_TIMEOUT
    assert ping_after_fault(ph, port, 0) == sdk.COMM_SUCCESS
    chain.corrupt_replies(1)
    assert ph.ping(port, 0)[1] == sdk.COMM_RX_CORRUPT
    chain.silence(3)
    assert ph.ping(port, 3)[1] == sdk.COMM_RX_TIMEOUT
    chain.silence(3, False)
    assert ping_after_fault(ph, port, 3) == sdk.COMM_SUCCESS
    assert chain.log.dropped == 1 and chain.log.corrupted == 1
