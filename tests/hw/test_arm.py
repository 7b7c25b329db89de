"""The Dynamixel arm against the emulated chain: set-up with read-back, conversions, limits,
faults, retries, reboot-and-resume and torque-off on every way out."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from panoptes_hw.clock import MonotonicClock
from panoptes_hw.dynamixel import (
    ArmCalibration,
    CommunicationError,
    DynamixelArm,
    Reg,
    ServoFaultError,
    SetupError,
    TorqueOffError,
)
from panoptes_hw.dynamixel.arm import ArmConfig
from panoptes_hw.dynamixel.calibration import JointCalibration
from panoptes_hw.emulator import EmulatorConfig, ServoChain

from .conftest import make_arm

TICK = 2 * math.pi / 4096


def test_setup_writes_every_value_and_reads_it_back(chain, arm):
    for i in range(9):
        assert chain.read_register(i, Reg.OPERATING_MODE) == 5
        assert chain.read_register(i, Reg.POSITION_P_GAIN) == 600
        assert chain.read_register(i, Reg.POSITION_I_GAIN) == 0
        assert chain.read_register(i, Reg.POSITION_D_GAIN) == 200
        assert chain.read_register(i, Reg.GOAL_CURRENT) == 550
        assert chain.read_register(i, Reg.RETURN_DELAY_TIME) == 0
        assert chain.read_register(i, Reg.TORQUE_ENABLE) == 0


def test_setup_value_that_does_not_stick_raises(chain, robot, sysfs):
    servo = chain.servo(3)
    original = servo.write

    def ignore_gains(address, data):  # firmware that acknowledges but keeps its own P gain
        return 0 if address == 84 else original(address, data)

    servo.write = ignore_gains
    with pytest.raises(SetupError, match=r"servo 3 position_p_gain: wrote 600, read back 1100"):
        make_arm(chain.port, robot, sysfs).connect()


def test_latency_timer_warning_says_how_to_fix_it(chain, robot, sysfs, caplog):
    device = chain.port.rsplit("/", 1)[1]
    timer = sysfs / "bus" / "usb-serial" / "devices" / device / "latency_timer"
    timer.parent.mkdir(parents=True)
    timer.write_text("16\n")
    with caplog.at_level(logging.WARNING), make_arm(chain.port, robot, sysfs) as arm:
        assert not arm.latency_check.ok and arm.latency_check.value_ms == 16
    assert f"echo 1 | sudo tee {timer}" in caplog.text and "udev" in caplog.text
    timer.write_text("1\n")
    with make_arm(chain.port, robot, sysfs) as arm:
        assert arm.latency_check.ok


def test_missing_servo_and_wrong_model_are_named(robot, sysfs):
    with ServoChain(EmulatorConfig(ids=tuple(range(8)))) as short:
        with pytest.raises(SetupError, match=r"servos \[8\] do not answer ping"):
            make_arm(short.port, robot, sysfs, retries=0).connect()
    with ServoChain() as chain:
        chain.servo(2)._set(Reg.MODEL_NUMBER, 1200)
        with pytest.raises(SetupError, match="servo 2 is model number 1200"):
            make_arm(chain.port, robot, sysfs).connect()


def test_ticks_to_model_radians_with_offsets_signs_and_clamping(chain, robot, sysfs):
    joints = tuple(
        JointCalibration(joint=n, servo_id=i, offset_ticks=100 if i == 0 else 0, sign=-1 if i == 0 else 1)
        for i, n in enumerate(robot.joint_names)
    )
    cal = ArmCalibration(arm="follower", model="XC330-M288-T", ticks_per_turn=4096, joints=joints)
    chain.set_hand_positions([2148] + [2048 + 512] * 8)  # servo 0 sits at its offset home
    arm = DynamixelArm(ArmConfig(port=chain.port, sysfs_root=str(sysfs), max_velocity=1000.0), robot, cal)
    with arm:
        q = arm.read_joints().position
        assert q[0] == pytest.approx(0.0) and q[1:] == pytest.approx(np.full(8, 512 * TICK))  # servo - pi
        arm.enable_torque()
        arm.command_joints(np.full(9, 3.0))  # far past the +-pi/2 limits
        goals = [chain.read_register(i, Reg.GOAL_POSITION) for i in range(9)]
    assert goals[0] == 1024 + 100  # sign -1: model +pi/2 is servo pi - pi/2, plus the offset
    assert goals[1:] == [3072] * 8  # model +pi/2 = servo 3pi/2
    with pytest.raises(ValueError, match="NaN"):
        arm.clamp(np.full(9, np.nan))


def test_goal_steps_are_velocity_limited(chain, robot, sysfs):
    with make_arm(chain.port, robot, sysfs, max_velocity=1.5) as arm:
        arm.enable_torque()
        start = chain.read_register(4, Reg.GOAL_POSITION)
        steps = []
        for _ in range(5):
            arm.command_joints(np.full(9, 1.0))
            steps.append(chain.read_register(4, Reg.GOAL_POSITION))
            time.sleep(1 / 30)
    deltas = np.diff([start, *steps])
    assert (deltas > 0).all() and deltas.max() * TICK <= 1.5 * 0.1 + TICK  # at most max_velocity * 0.1 s
    assert (steps[-1] - start) * TICK < 0.5  # five ticks did not reach the 1 rad target


@pytest.mark.parametrize("how", ["return", "exception", "ctrl-c"])
def test_torque_goes_off_on_every_way_out(chain, robot, sysfs, how):
    arm = make_arm(chain.port, robot, sysfs)
    with pytest.raises((RuntimeError, KeyboardInterrupt)) if how != "return" else _nothing():
        with arm:
            arm.enable_torque()
            assert all(chain.read_register(i, Reg.TORQUE_ENABLE) == 1 for i in range(9))
            if how == "exception":
                raise RuntimeError("boom")
            if how == "ctrl-c":
                raise KeyboardInterrupt
    assert all(chain.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(9))


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_faults_report_servo_temperature_and_voltage(chain, arm, caplog):
    arm.enable_torque()
    chain.set_temperature(3, 75)
    chain.set_input_voltage(5, 3.1)
    chain.set_overload(7)
    with caplog.at_level(logging.WARNING):
        state = arm.read_state()
        arm.read_state()
    by_id = {f.servo_id: f for f in state.faults}
    assert set(by_id) == {3, 7}  # factory Shutdown (52) does not latch an input-voltage error...
    assert by_id[3].describe() == "servo 3 (joint3): overheating (temperature 75 °C, limit 70 °C)"
    assert "overload" in by_id[7].describe()
    # ...so the driver compares Present Input Voltage with the limits itself, and says so once
    assert arm.voltage_out_of_range == ((5, 3.1, 3.5, 7.0),)
    warnings = [r.getMessage() for r in caplog.records if "input voltage" in r.getMessage()]
    assert warnings == ["arm follower: servo 5 (joint5) input voltage 3.1 V is outside its limits 3.5-7.0 V; "
                        "check the power supply"]  # fmt: skip
    assert 3 in state.hot
    with pytest.raises(ServoFaultError, match="servo 3 .*overheating.*cool"):
        arm.read_joints()
    assert chain.read_register(3, Reg.TORQUE_ENABLE) == 0  # the servo shut itself down
    assert chain.read_register(5, Reg.TORQUE_ENABLE) == 1  # input voltage is not in Shutdown by default


def test_reboot_and_resume_never_jumps_to_a_stale_goal(chain, robot, sysfs):
    clock = MonotonicClock()
    with make_arm(chain.port, robot, sysfs, approach_velocity=3.0) as arm:
        arm.enable_torque()
        pose_a = np.full(9, 0.3)
        arm.approach(pose_a, clock)
        chain.set_temperature(4, 76)  # servo 4 shuts down...
        arm.read_state()
        chain.servo(4).hand_position = 2048 - 200.0  # ...and sags while it is limp
        chain.positions()
        chain.set_temperature(4, 45)  # cooled down
        t_reboot = time.monotonic()
        assert arm.reboot_and_resume(clock) == (4,)
        writes = [(t, tick) for t, i, tick in chain.log.goal_writes if i == 4 and t > t_reboot]
        assert writes[0][1] == 2048 - 200  # held where it sagged, not the old goal or the default
        chain.servo(4).hand_position = None
        time.sleep(0.1)
        assert abs(chain.positions()[4] - (2048 - 200)) < 2  # and it stayed there
        n_before = len(chain.log.goal_writes)
        arm.approach(pose_a, clock)  # back to the target, slowly
        ticks = [tick for _, i, tick in chain.log.goal_writes[n_before:] if i == 4]
        assert np.abs(np.diff([2048 - 200, *ticks])).max() * TICK <= 3.0 / 30 + 2 * TICK
        assert arm.read_joints().position[4] == pytest.approx(0.3, abs=0.03)


def test_approach_arrives_at_a_fast_moving_target_but_a_blocked_joint_still_times_out(chain, robot, sysfs):
    """A follower trails a moving leader by a few control ticks, so the arrival check allows what the
    target moved in those ticks (a fixed 0.03 rad failed whenever the leader moved fast or a loaded
    machine stretched a tick: a CI failure once). A joint held by a hand never arrives."""
    clock = MonotonicClock()
    t0 = time.monotonic()

    def leader() -> np.ndarray:  # every joint swinging at up to 1.2 rad/s, never still together
        t = time.monotonic() - t0
        return 0.4 * np.sin(3.0 * t + np.arange(9))

    with make_arm(chain.port, robot, sysfs, approach_velocity=4.0) as arm:
        arm.enable_torque()
        arm.approach(leader, clock, timeout_s=6.0)
        lag = np.abs(arm.read_joints().position - leader())
        assert lag.max() < 0.03 + 3 * 1.2 * 3 / 30 + 0.05  # near the leader: a few ticks of its motion
        held = chain.servo(6)  # joint 6 jammed 0.9 rad out, beyond the leader's swing
        held.position = 2048 + 600.0
        held.drive = lambda servo: setattr(servo, "velocity", 0.0) or 0.0
        with pytest.raises(TimeoutError, match="joint6 is still"):
            arm.approach(leader, clock, timeout_s=1.5)


def test_timeouts_and_crc_errors_are_retried_then_surface(chain, arm):
    chain.drop_replies(2, servo_id=1)  # two attempts time out at servo 1, the third succeeds
    arm.read_state()
    chain.corrupt_replies(2, servo_id=6)
    arm.read_state()
    assert arm.bus.stats.retries == 4
    chain.drop_replies(100, servo_id=2)
    with pytest.raises(CommunicationError, match=r"failed after 4 attempt\(s\).*servo 2") as err:
        arm.read_state()
    assert err.value.servo_ids == (2,)
    chain.drop_replies(0)
    chain.silence(7)
    with pytest.raises(CommunicationError, match="servo 7"):
        arm.read_joints()
    chain.silence(7, False)
    arm.read_joints()
    for i in range(9):  # the whole chain goes quiet mid-session (its power): the first to answer is named,
        chain.silence(i)  # with what else it can be
    with pytest.raises(CommunicationError, match=r"servo 0\).*Servo 0 answers first.*whole arm went quiet"):
        arm.read_joints()
    for i in range(9):
        chain.silence(i, False)
    arm.read_joints()


def test_an_unplugged_adapter_is_a_communication_error_and_exit_still_works(robot, sysfs):
    chain = ServoChain()
    chain.start()
    arm = make_arm(chain.port, robot, sysfs)
    arm.connect()
    chain.stop()  # the U2D2 is pulled out
    with pytest.raises(CommunicationError, match="serial port is gone|failed after"):
        arm.read_state()
    with pytest.raises(TorqueOffError, match=r"servos \[0, 1, 2, 3, 4, 5, 6, 7, 8\].*serial port is gone") as e:
        arm.disconnect()  # the torque cannot be confirmed off: it says so, naming every servo
    assert e.value.servo_ids == tuple(range(9))
    assert not arm.bus.connected


def test_nothing_answering_names_the_port_and_the_baud_rate(chain, robot, sysfs):
    for i in range(9):
        chain.silence(i)
    arm = make_arm(chain.port, robot, sysfs, retries=0)
    with pytest.raises(SetupError, match=rf"nothing answered on {chain.port} at 4000000 bit/s.*powered") as e:
        arm.connect()
    assert "servo 0" not in str(e.value)
    assert not arm.bus.connected
