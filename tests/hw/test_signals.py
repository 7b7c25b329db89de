"""Torque off on every exit, whatever moment the signal lands.

A subprocess runs the teleop loop (leader, follower, recording) against two emulated chains this
process owns. SIGINT and SIGTERM arrive at random moments, some steered inside a sync read (the
follower chain sends the signal on receiving a sync read, then waits a few ms before replying: the
host is then inside the transaction, waiting for the replies), some inside a sync write (sent
while the packet is half written). After each, Torque Enable (64) is read on every servo of both
chains from the emulator's side. Several signals per subprocess keep it fast.

The full run (50 + 50) is marked slow; the default suite runs a smaller one of each mode.
"""

from __future__ import annotations

import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from panoptes_hw.dynamixel import Reg
from panoptes_hw.emulator import ServoChain
from panoptes_hw.emulator.protocol import Instruction

HARNESS = Path(__file__).with_name("signal_harness.py")


class Harness:
    def __init__(self, leader: ServoChain, follower: ServoChain, mode: str) -> None:
        env = dict(os.environ)
        self.proc = subprocess.Popen(
            [sys.executable, str(HARNESS), leader.port, follower.port, mode],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1, env=env,
        )  # fmt: skip
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())
        self.lines.put(None)

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def expect(self, prefix: str, timeout_s: float = 30.0) -> str:
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"no {prefix!r} from the harness within {timeout_s} s") from None
        if line is None:
            raise AssertionError(f"the harness exited ({self.proc.wait()}) before {prefix!r}")
        assert line.startswith(prefix), f"expected {prefix!r}, the harness said {line!r}"
        return line

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("quit")
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()


def torque_on(chain: ServoChain) -> list[int]:
    return [i for i in range(9) if chain.read_register(i, Reg.TORQUE_ENABLE) != 0]


def run_signals(n_each: int, mode: str, seed: int) -> Counter:
    """``n_each`` SIGINTs and ``n_each`` SIGTERMs, a third each steered into a sync read, a third into
    a sync write, a third at a random moment. Returns where they landed (the host's own record)."""
    rng = random.Random(seed)
    plan = [(s, ("read", "write", "any")[k % 3]) for s in (signal.SIGINT, signal.SIGTERM) for k in range(n_each)]
    rng.shuffle(plan)
    landed: Counter = Counter()
    failures: list[str] = []
    with ServoChain() as leader, ServoChain() as follower:
        h = Harness(leader, follower, mode)
        try:
            for n, (signum, where) in enumerate(plan):
                steer = {"armed": False}

                def on_instruction(pkt, signum=signum, steer=steer):
                    if steer["armed"] and pkt.instruction == Instruction.SYNC_READ:
                        steer["countdown"] -= 1
                        if steer["countdown"] == 0:
                            steer["armed"] = False
                            os.kill(h.proc.pid, signum)
                            steer["sent"] = time.monotonic()
                            return 0.004  # the host waits for the replies meanwhile
                    return None

                follower.on_instruction = on_instruction
                if where == "write":
                    h.send(f"sig {int(signum)}")
                    h.send(f"go write {rng.randint(1, 8)}")
                else:
                    h.send("go any")
                h.expect("READY")
                if where == "read":
                    steer["countdown"] = rng.randint(1, 8)
                    steer["armed"] = True
                elif where == "any":
                    time.sleep(rng.uniform(0.0, 0.12))
                    h.proc.send_signal(signum)
                done = h.expect("DONE")
                follower.on_instruction = None
                fields = dict(w.split("=", 1) for w in done.split()[1:])
                landed[(where, fields["inside"].split("_of_")[0])] += 1
                on = {"follower": torque_on(follower), "leader": torque_on(leader)}
                want = f"Interrupted:{int(signum)}" if mode == "held" else "KeyboardInterrupt"
                if fields["exc"] != want or any(on.values()):
                    failures.append(f"signal {n} ({signum.name}, {where}): {done}; torque on: {on}")
        finally:
            h.close()
    assert not failures, "\n".join(failures)
    return landed


def _check_steering(landed: Counter, mode: str) -> None:
    if mode != "held":
        return
    # the host's own record of where each steered signal arrived
    assert all(inside == "sync_read" for (where, inside) in landed if where == "read"), landed
    assert all(inside == "sync_write" for (where, inside) in landed if where == "write"), landed


@pytest.mark.parametrize(("mode", "n_each"), [("held", 5), ("raw", 2)])
def test_torque_off_after_signals_at_any_moment(mode, n_each):
    """``held``: the CLI's handler holds a signal back until the transaction ends. ``raw``: a handler
    that raises inside the SDK (a library user's), so the bus must clear the SDK's "in use" flag
    and the stale replies itself before the torque-off."""
    landed = run_signals(n_each, mode, seed=1 if mode == "held" else 2)
    _check_steering(landed, mode)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["held", "raw"])
def test_torque_off_after_50_sigint_and_50_sigterm(mode):
    t0 = time.monotonic()
    landed = run_signals(50, mode, seed=9)
    _check_steering(landed, mode)
    print(f"\n{mode}: 100 signals in {time.monotonic() - t0:.1f} s; landed {dict(landed)}")
