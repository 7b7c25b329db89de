"""One folder, one process: the flock is refused with the holder's pid, shared inside a process, gone
when its holder dies, and never held by a forked child."""

import os
import subprocess
import sys
import time

import pytest

from panoptes.errors import BusyError
from panoptes.locks import FolderLock

BUSY = "{root} is busy ({holder})"
TRY = "from panoptes.locks import FolderLock; FolderLock.acquire({root!r}, busy='{{root}} is busy ({{holder}})', hint='h')"


def try_in_another_process(root) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", TRY.format(root=str(root))], capture_output=True, text=True)


def test_another_process_is_refused_with_the_holder_pid_until_it_is_released(tmp_path):
    lock = FolderLock.acquire(tmp_path, busy=BUSY, hint="h")
    again = FolderLock.acquire(tmp_path, busy=BUSY, hint="h")  # the same process shares it
    assert again is lock and lock.users == 2
    other = try_in_another_process(tmp_path)
    assert other.returncode != 0 and f"{tmp_path} is busy (pid {os.getpid()})" in other.stderr
    lock.release()
    assert try_in_another_process(tmp_path).returncode != 0  # one user left
    lock.release()
    assert try_in_another_process(tmp_path).returncode == 0, try_in_another_process(tmp_path).stderr


def test_the_lock_dies_with_its_holder(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", TRY.format(root=str(tmp_path)) + "; import time; time.sleep(60)"])
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                FolderLock.acquire(tmp_path, busy=BUSY, hint="h").release()  # not taken yet
            except BusyError as e:
                assert f"(pid {holder.pid})" in str(e)
                break
            assert time.monotonic() < deadline
            time.sleep(0.05)
        holder.kill()
        holder.wait()
        FolderLock.acquire(tmp_path, busy=BUSY, hint="h").release()  # SIGKILL left nothing behind
    finally:
        holder.kill()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork")
def test_a_forked_child_does_not_keep_the_folder(tmp_path):
    lock = FolderLock.acquire(tmp_path, busy=BUSY, hint="h")
    pid = os.fork()
    if pid == 0:  # a DataLoader worker, say, that outlives its parent's use of the folder
        time.sleep(5)
        os._exit(0)
    try:
        lock.release()
        other = try_in_another_process(tmp_path)
        assert other.returncode == 0, other.stderr
    finally:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
