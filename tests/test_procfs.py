"""panoptes.procfs against real processes: the stat fields past an awkward command name, the state of
a zombie, and the walk over descendants."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from panoptes import procfs

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux's /proc")


def test_fields_are_split_after_the_last_parenthesis_of_the_command_name():
    # a command name may hold spaces and parentheses; the state must still be the state
    child = subprocess.Popen(
        [sys.executable, "-c", "open('/proc/self/comm', 'w').write('a) b (c'); import time; time.sleep(30)"]
    )
    try:
        deadline = time.monotonic() + 10
        while open(f"/proc/{child.pid}/comm").read().strip() != "a) b (c" and time.monotonic() < deadline:
            time.sleep(0.01)
        fields = procfs.stat_fields(child.pid)
        assert fields[procfs.STATE] in ("R", "S")
        assert int(fields[procfs.STARTTIME]) >= int(procfs.stat_fields(os.getpid())[procfs.STARTTIME])
        assert procfs.descendants(os.getpid()).count(child.pid) == 1
    finally:
        child.kill()
        child.wait()


def test_a_zombie_reads_as_such_and_a_reaped_process_as_none():
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while procfs.state(child.pid) != "Z" and time.monotonic() < deadline:  # exited, not reaped
        time.sleep(0.01)
    assert procfs.state(child.pid) == "Z"
    child.wait()
    assert procfs.state(child.pid) is None
    with pytest.raises(FileNotFoundError):
        procfs.stat_fields(child.pid)


def test_descendants_reach_grandchildren():
    code = "import subprocess, sys, time; p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(30)']); print(p.pid, flush=True); time.sleep(30)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        grandchild = int(child.stdout.readline())
        assert {child.pid, grandchild} <= set(procfs.descendants(os.getpid()))
        assert procfs.descendants(child.pid) == [grandchild]
    finally:
        os.kill(grandchild, 9)
        child.kill()
        child.wait()
