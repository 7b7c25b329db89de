"""``sim collect --workers 2`` with a worker that stops answering (``kill -STOP``): the command never
waits forever. A stopped worker holding an episode is named after the deadline, with what was kept;
one stopped while idle does not keep the command from exiting; a SIGINT meanwhile counts the
committed episodes instead of saying that nothing was saved."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SLOW_EPISODES = ["--task", "sweep-easy", "--size", "16", "--set", "episode_seconds=2", "--no-progress"]
# Enough episodes that some are still to be sent when the first is committed: with 4, a parent slowed
# by a busy machine could commit the first after both workers had taken the last, and the worker the
# test stops was then idle, so the command finished every episode and exited 0.
EPISODES = 8


def start(out: Path, *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-m", "panoptes.cli.main", "sim", "collect", "--out", str(out), "--workers", "2",
            "--episodes", str(EPISODES), *SLOW_EPISODES, *extra]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        kids += [int(k) for k in text]
    return kids


def committed(out: Path) -> int:
    try:
        return json.loads((out / "manifest.json").read_text())["n_episodes"]
    except (OSError, ValueError, KeyError):
        return 0


def wait_until(cond, proc, timeout=180.0, what=""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def pool_workers(proc) -> list[int]:
    """The two spawned workers (the spawn start method's resource tracker is a child too)."""

    def two():
        pids = [p for p in children(proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
        return pids if len(pids) >= 2 else None

    return wait_until(two, proc, what="two workers")


@pytest.fixture
def stopped():
    pids: list[int] = []
    yield pids
    for pid in pids:  # a test that failed must not leave a stopped process behind
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_worker_stopped_mid_episode_is_named_after_the_deadline(tmp_path, stopped):
    out = tmp_path / "data"
    proc = start(out, "--episode-timeout", "30")
    workers = pool_workers(proc)
    wait_until(lambda: committed(out) >= 1, proc, what="a first episode")
    victim = workers[0]
    os.kill(victim, signal.SIGSTOP)  # both workers are busy: 7 episodes are left for 2 workers
    stopped.append(victim)
    t0 = time.monotonic()
    stdout, stderr = proc.communicate(timeout=120)
    assert time.monotonic() - t0 < 75  # the 30-s deadline, and no wait on the stopped worker at the end
    kept = committed(out)
    lines = stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in stderr, stderr
    assert lines[-2].startswith("error: ") and f"worker pid {victim} is stopped" in lines[-2], stderr
    assert f"the {kept} episode(s) committed before are kept in {out}" in lines[-1], stderr
    assert 1 <= kept < EPISODES and len(list(out.glob("*.tar"))) == kept
    assert not [p for p in children(os.getpid()) if p == victim] or not Path(f"/proc/{victim}").exists()


def test_sigint_while_a_worker_is_stopped_counts_what_was_kept(tmp_path, stopped):
    out = tmp_path / "data"
    proc = start(out)  # the default deadline: minutes
    workers = pool_workers(proc)
    wait_until(lambda: committed(out) >= 1, proc, what="a first episode")
    os.kill(workers[0], signal.SIGSTOP)
    stopped.append(workers[0])
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)  # before: it never exited
    kept = committed(out)
    assert proc.returncode == 130, stderr
    assert "nothing was saved yet" not in stderr and "Traceback" not in stderr, stderr
    assert re.search(rf"interrupted: kept {kept} episode\(s\)", stdout) and kept >= 1, stdout
    assert "Collect the rest with" in stderr


def test_a_worker_stopped_while_idle_does_not_keep_the_command_running(tmp_path, stopped):
    out = tmp_path / "data"
    proc = start(out, "--episodes", "1")  # one episode: the second worker never has work
    workers = pool_workers(proc)
    wait_until(lambda: committed(out) >= 1 or None, proc, what="the episode")
    for pid in workers:
        if Path(f"/proc/{pid}").exists():
            os.kill(pid, signal.SIGSTOP)
            stopped.append(pid)
    stdout, stderr = proc.communicate(timeout=60)  # before: Pool.terminate joined the stopped worker forever
    assert proc.returncode == 0, stderr
    assert committed(out) == 1 and "wrote 1 episode(s)" in stdout
