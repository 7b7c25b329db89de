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


# The XC330-M288-T page of the ROBOTIS e-Manual (emanual.robotis.com/docs/en/dxl/x/xc330-m288/):
# register -> (address, size, access, initial value or None where it gives none, range low, high).
E_MANUAL_XC330_M288 = {
    Reg.MODEL_NUMBER: (0, 2, "R", 1240, None, None),
    Reg.MODEL_INFORMATION: (2, 4, "R", None, None, None),
    Reg.FIRMWARE_VERSION: (6, 1, "R", None, None, None),
    Reg.ID: (7, 1, "RW", 1, 0, 252),
    Reg.BAUD_RATE: (8, 1, "RW", 1, 0, 6),
    Reg.RETURN_DELAY_TIME: (9, 1, "RW", 250, 0, 254),
    Reg.DRIVE_MODE: (10, 1, "RW", 0, 0, 5),
    Reg.OPERATING_MODE: (11, 1, "RW", 3, 0, 16),
    Reg.SECONDARY_ID: (12, 1, "RW", 255, 0, 252),
    Reg.PROTOCOL_TYPE: (13, 1, "RW", 2, 2, 22),
    Reg.HOMING_OFFSET: (20, 4, "RW", 0, -1_044_479, 1_044_479),
    Reg.MOVING_THRESHOLD: (24, 4, "RW", 10, 0, 1023),
    Reg.TEMPERATURE_LIMIT: (31, 1, "RW", 70, 0, 100),
    Reg.MAX_VOLTAGE_LIMIT: (32, 2, "RW", 70, 31, 70),
    Reg.MIN_VOLTAGE_LIMIT: (34, 2, "RW", 35, 31, 70),
    Reg.PWM_LIMIT: (36, 2, "RW", 885, 0, 885),
    Reg.CURRENT_LIMIT: (38, 2, "RW", 2352, 0, 2352),
    Reg.VELOCITY_LIMIT: (44, 4, "RW", 350, 0, 2047),
    Reg.MAX_POSITION_LIMIT: (48, 4, "RW", 4095, 0, 4095),
    Reg.MIN_POSITION_LIMIT: (52, 4, "RW", 0, 0, 4095),
    Reg.STARTUP_CONFIGURATION: (60, 1, "RW", 0, 0, 3),
    Reg.PWM_SLOPE: (62, 1, "RW", 140, 1, 255),
    Reg.SHUTDOWN: (63, 1, "RW", 52, None, None),
    Reg.TORQUE_ENABLE: (64, 1, "RW", 0, 0, 1),
    Reg.LED: (65, 1, "RW", 0, 0, 1),
    Reg.STATUS_RETURN_LEVEL: (68, 1, "RW", 2, 0, 2),
    Reg.REGISTERED_INSTRUCTION: (69, 1, "R", 0, None, None),
    Reg.HARDWARE_ERROR_STATUS: (70, 1, "R", 0, None, None),
    Reg.VELOCITY_I_GAIN: (76, 2, "RW", 1600, 0, 16383),
    Reg.VELOCITY_P_GAIN: (78, 2, "RW", 50, 0, 16383),
    Reg.POSITION_D_GAIN: (80, 2, "RW", 500, 0, 16383),
    Reg.POSITION_I_GAIN: (82, 2, "RW", 0, 0, 16383),
    Reg.POSITION_P_GAIN: (84, 2, "RW", 1100, 0, 16383),
    Reg.FEEDFORWARD_2ND_GAIN: (88, 2, "RW", 0, 0, 16383),
    Reg.FEEDFORWARD_1ST_GAIN: (90, 2, "RW", 0, 0, 16383),
    Reg.BUS_WATCHDOG: (98, 1, "RW", 0, 0, 127),
    Reg.GOAL_PWM: (100, 2, "RW", None, None, None),
    Reg.GOAL_CURRENT: (102, 2, "RW", None, None, None),
    Reg.GOAL_VELOCITY: (104, 4, "RW", None, None, None),
    Reg.PROFILE_ACCELERATION: (108, 4, "RW", 0, 0, 32767),
    Reg.PROFILE_VELOCITY: (112, 4, "RW", 0, 0, 32767),
    Reg.GOAL_POSITION: (116, 4, "RW", None, None, None),
    Reg.REALTIME_TICK: (120, 2, "R", None, None, None),
    Reg.MOVING: (122, 1, "R", 0, None, None),
    Reg.MOVING_STATUS: (123, 1, "R", 0, None, None),
    Reg.PRESENT_PWM: (124, 2, "R", None, None, None),
    Reg.PRESENT_CURRENT: (126, 2, "R", None, None, None),
    Reg.PRESENT_VELOCITY: (128, 4, "R", None, None, None),
    Reg.PRESENT_POSITION: (132, 4, "R", None, None, None),
    Reg.VELOCITY_TRAJECTORY: (136, 4, "R", None, None, None),
    Reg.POSITION_TRAJECTORY: (140, 4, "R", None, None, None),
    Reg.PRESENT_INPUT_VOLTAGE: (144, 2, "R", None, None, None),
    Reg.PRESENT_TEMPERATURE: (146, 1, "R", None, None, None),
    Reg.BACKUP_READY: (147, 1, "R", None, None, None),
}


def test_control_table_is_the_e_manuals():
    assert set(TABLE.registers) == set(E_MANUAL_XC330_M288)
    for reg, (address, size, access, initial, low, high) in E_MANUAL_XC330_M288.items():
        r = TABLE[reg]
        assert (r.address, r.size, r.access.value) == (address, size, access), reg
        if initial is not None:
            assert r.initial == initial, reg
        if low is not None:
            assert r.check(low) and r.check(high), reg
            assert not r.check(low - 1) and not r.check(high + 1), reg
    assert [v for v in range(0, 30) if TABLE[Reg.PROTOCOL_TYPE].check(v)] == [2, 20, 21, 22]
    assert [v for v in range(0, 30) if TABLE[Reg.OPERATING_MODE].check(v)] == [0, 1, 3, 4, 5, 16]


def test_goal_current_is_bounded_by_the_current_limit(chain, port, ph):
    goal = TABLE[Reg.GOAL_CURRENT].address
    assert ph.write2ByteTxRx(port, 1, goal, 2352) == (sdk.COMM_SUCCESS, 0)
    assert ph.write2ByteTxRx(port, 1, goal, 2353)[1] == 6  # data limit error
    assert ph.write2ByteTxRx(port, 1, TABLE[Reg.CURRENT_LIMIT].address, 1000) == (sdk.COMM_SUCCESS, 0)
    assert ph.write2ByteTxRx(port, 1, goal, (-1001) & 0xFFFF)[1] == 6
    assert ph.write2ByteTxRx(port, 1, goal, (-1000) & 0xFFFF) == (sdk.COMM_SUCCESS, 0)
