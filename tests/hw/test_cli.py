"""The CLI as a user drives it: `panoptes teleop record` in a subprocess whose terminal is a
pseudo-terminal we type keys into, against emulated arms and fake cameras."""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from panoptes.data.writer import read_manifest
from panoptes_hw.cli import register_commands
from panoptes_hw.dynamixel import ArmCalibration, Reg, identity_calibration
from panoptes_hw.emulator import EmulatorConfig, ServoChain
from panoptes_hw.emulator.protocol import Instruction


def test_entry_point_object_registers_the_commands():
    import argparse

    for call in (register_commands, register_commands.register):  # both ways the contract allows
        parser = argparse.ArgumentParser()
        call(parser.add_subparsers(dest="command"))
        args = parser.parse_args(["teleop", "record", "--config", "x.yaml", "--set", "follower.port=/dev/pts/9"])
        assert args.func.__name__ == "cmd_teleop_record" and args.set == ["follower.port=/dev/pts/9"]
        assert (
            parser.parse_args(["rollout", "--checkpoint", "c.ckpt", "--config", "x.yaml"]).func.__name__
            == "cmd_rollout"
        )
        rollout = ["rollout", "--checkpoint", "c.ckpt", "--config", "x.yaml"]
        assert parser.parse_args(rollout).threads is None  # the free cores, then the load (threads.govern)
        assert parser.parse_args([*rollout, "--threads", "1"]).threads == 1
        assert parser.parse_args(["teleop", "cameras", "status", "--config", "x.yaml"]).seconds == 5.0
        assert parser.parse_args(["hw", "bench", "--skip", "cameras"]).skip == ["cameras"]


def _read_until(fd: int, needle: str, timeout_s: float = 30.0) -> str:
    text, deadline = "", time.monotonic() + timeout_s
    while needle not in text:
        assert time.monotonic() < deadline, f"never saw {needle!r} in:\n{text[-3000:]}"
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            try:
                text += os.read(fd, 65536).decode(errors="replace")
            except OSError:
                break
    return text


def _teleop_config(tmp_path: Path, robot, leader: ServoChain, follower: ServoChain) -> tuple[Path, dict]:
    cal = {}
    for arm in ("leader", "follower"):
        cal[arm] = identity_calibration(
            arm=arm, model="XC330-M288-T", ticks_per_turn=4096, servo_ids=range(9), joint_names=robot.joint_names
        ).save(tmp_path / f"{arm}.json")
    cfg = {
        "follower": {"port": follower.port, "calibration": "follower.json", "approach_velocity": 4.0},
        "leader": {"name": "leader", "port": leader.port, "calibration": "leader.json"},
        "cameras": {
            "devices": [{"name": n, "source": "fake", "width": 32, "height": 24} for n in ("head_tip", "head_front")]
        },
        "teleop": {"output": str(tmp_path / "demos")},
    }
    (tmp_path / "hw.yaml").write_text(yaml.safe_dump(cfg))
    return tmp_path / "hw.yaml", cal


def _spawn(argv: list[str]) -> tuple[subprocess.Popen, int]:
    """The CLI with a pseudo-terminal as its terminal: (process, our end of the terminal)."""
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "panoptes.cli.main", *argv], stdin=slave, stdout=slave, stderr=slave, close_fds=True
    )
    os.close(slave)
    return proc, master


def test_teleop_record_from_the_keyboard(robot, tmp_path):
    with ServoChain() as leader, ServoChain() as follower:
        leader.hand_motion = lambda t: [2048 + 100 * math.sin(t + k) for k in range(9)]
        config, cal = _teleop_config(tmp_path, robot, leader, follower)
        proc, master = _spawn(["teleop", "record", "--config", str(config)])
        try:
            _read_until(master, "moving the follower")
            _read_until(master, "IDLE")
            os.write(master, b"s")
            _read_until(master, "RECORDING ep000000 12 steps")
            os.write(master, b"e")
            out = _read_until(master, "saved ep000000")
            os.write(master, b"q")
            out += _read_until(master, "saved 1 episode(s)")
            assert proc.wait(timeout=20) == 0, out[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
            os.close(master)
        assert all(follower.read_register(i, Reg.TORQUE_ENABLE) == 0 for i in range(9))
    manifest = read_manifest(tmp_path / "demos")
    assert manifest["n_episodes"] == 1 and manifest["episodes"][0]["length"] >= 12
    assert Path(cal["leader"]).exists()


def test_sigterm_mid_session_exits_143_with_the_torque_off(robot, tmp_path):
    with ServoChain() as leader, ServoChain() as follower:
        config, _ = _teleop_config(tmp_path, robot, leader, follower)
        proc, master = _spawn(["teleop", "record", "--config", str(config), "--on-interrupt", "discard"])
        try:
            _read_until(master, "IDLE")
            os.write(master, b"s")
            _read_until(master, "RECORDING")
            proc.send_signal(signal.SIGTERM)
            out = _read_until(master, "discarded 1")
            assert proc.wait(timeout=20) == 143, out[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
            os.close(master)
        assert [follower.read_register(i, Reg.TORQUE_ENABLE) for i in range(9)] == [0] * 9


def test_torque_off_not_confirmed_is_red_names_the_servo_and_exits_1(robot, tmp_path):
    with ServoChain() as leader, ServoChain() as follower:
        config, _ = _teleop_config(tmp_path, robot, leader, follower)
        proc, master = _spawn(["teleop", "record", "--config", str(config), "--on-interrupt", "discard"])
        try:
            _read_until(master, "IDLE")
            follower.silence(4)  # a cable comes loose: servo 4 can no longer be told to let go
            time.sleep(0.3)
            proc.send_signal(signal.SIGINT)
            out = _read_until(master, "before touching it.\033[0m")
            assert proc.wait(timeout=20) == 1, out[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
            os.close(master)
        i = out.find("could not confirm")
        assert "\033[1;31mDANGER: arm 'follower': could not confirm torque off on servos [4]" in out, repr(
            out[i - 300 : i]
        )
        follower.silence(4, False)
        on = [follower.read_register(i, Reg.TORQUE_ENABLE) for i in range(9)]
        assert on == [0, 0, 0, 0, 1, 0, 0, 0, 0]  # the emulator agrees: only servo 4 still holds torque


SHIPPED = Path(__file__).parents[2] / "hardware_drivers" / "configs" / "robopanoptes.yaml"


def test_first_calibration_with_the_shipped_config(robot, tmp_path):
    """README, first run: `panoptes teleop calibrate --config CONFIG --arm leader`, with the shipped
    config (copied, so the file lands beside the copy) and no calibration file yet."""
    config = tmp_path / "robopanoptes.yaml"
    config.write_text(SHIPPED.read_text())
    offsets = [37 * k - 150 for k in range(9)]
    signs = [1, -1, 1, 1, -1, -1, 1, -1, 1]
    with ServoChain() as leader:
        leader.set_hand_positions([2048 + o for o in offsets])
        proc = subprocess.Popen(
            [sys.executable, "-m", "panoptes.cli.main", "teleop", "calibrate", "--config", str(config),
             "--set", f"leader.port={leader.port}", "--arm", "leader"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        out = _read_until(proc.stdout.fileno(), "[1/2]")
        proc.stdin.write(b"\n")
        proc.stdin.flush()
        out += _read_until(proc.stdout.fileno(), "[2/2]")
        leader.set_hand_positions([2048 + o + s * 512 for o, s in zip(offsets, signs)])  # about 45 deg each
        proc.stdin.write(b"\n")
        proc.stdin.flush()
        rest, _ = proc.communicate(timeout=30)
        out += rest.decode()
        assert proc.returncode == 0, out[-3000:]
    written = tmp_path / "calibration" / "leader.json"
    assert f"wrote {written}" in out
    cal = ArmCalibration.load(written)
    assert [j.offset_ticks for j in cal.joints] == offsets
    assert [j.sign for j in cal.joints] == signs


def test_hw_bench_measures_a_chain_on_any_port(capsys):
    from panoptes.cli.main import main

    with ServoChain(EmulatorConfig(ids=(3, 5, 7))) as chain:
        argv = ["hw", "bench", "--port", chain.port, "--baud", "4000000", "--ids", "3", "5", "7"]
        assert main([*argv, "--skip", "cameras", "--seconds", "0.5", "--reads", "20"]) == 0
        out = capsys.readouterr().out
        assert f"3 servos [3, 5, 7] on {chain.port} at 4000000 bit/s" in out and "sync read" in out, out
        assert chain.log.instructions[Instruction.SYNC_READ] >= 20 + 2 * 14  # its reads went to this chain
        assert [chain.read_register(i, Reg.TORQUE_ENABLE) for i in (3, 5, 7)] == [0, 0, 0]  # nothing moved
        assert main([*argv[:-4], "--ids", "3", "4", "--skip", "cameras", "loop", "--reads", "5"]) == 1
        assert "servos [4] do not answer on" in capsys.readouterr().err
