"""Thread counts from the free cores, changed with the load (``panoptes.threads``).

The OpenMP checks run in fresh interpreters: the wait policy is read when torch loads OpenMP."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from panoptes import procfs, threads
from panoptes.lab.bench.common import busy_processes

SRC = os.path.dirname(os.path.dirname(threads.__file__))


def python(code: str, **env: str) -> str:
    e = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "KMP_BLOCKTIME")}
    e.update(env, PYTHONPATH=SRC + os.pathsep + e.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


def test_auto_threads_counts_cores_mostly_idle():
    assert threads.auto_threads(2, 1.95) == 2
    assert threads.auto_threads(2, 1.75) == 2  # a core 75 % idle counts
    assert threads.auto_threads(2, 1.5) == 1  # one busy core and a half-busy one
    assert threads.auto_threads(2, 0.95) == 1
    assert threads.auto_threads(2, 0.0) == 1  # never zero
    assert threads.auto_threads(4, 9.0) == 4  # never more than usable


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")
def test_free_cores_sees_a_busy_process_on_our_cpu():
    cpu = sorted(os.sched_getaffinity(0))[0]
    before = os.sched_getaffinity(0)
    with busy_processes(1, settle_s=0.2) as pids:
        os.sched_setaffinity(pids[0], {cpu})
        os.sched_setaffinity(0, {cpu})
        try:
            time.sleep(0.2)
            usable, free = threads.free_cores(sample_s=0.3)
        finally:
            os.sched_setaffinity(0, before)
    assert usable == 1
    assert free < 0.5, f"one CPU with a process spinning on it measured {free:.2f} free"
    assert threads.auto_threads(usable, free) == 1


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")
def test_free_cores_does_not_count_our_own_child_as_load():
    """A stage that starts while this process's own worker still spins (collection's workers ending,
    the data writer) sees its cores as free: the worker is ours, not another job's."""
    cpu = sorted(os.sched_getaffinity(0))[0]
    before = os.sched_getaffinity(0)
    child = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        os.sched_setaffinity(child.pid, {cpu})
        os.sched_setaffinity(0, {cpu})
        time.sleep(0.3)
        usable, free = threads.free_cores(sample_s=0.4)
    finally:
        os.sched_setaffinity(0, before)
        child.kill()
        child.wait()
    assert usable == 1
    assert free > threads.FREE_FRACTION, f"our own spinning child counted as load: {free:.2f} free"


def test_explicit_threads_win_and_later_calls_keep_them():
    import torch

    old, saved = torch.get_num_threads(), threads.current()
    try:
        threads.reset()
        assert threads.configure(1).reason == "explicit" and torch.get_num_threads() == 1
        kept = threads.configure(why="training")  # what fit.train calls: the command line's choice stays
        assert kept.threads == 1 and kept.reason == "explicit"
        with pytest.raises(ValueError, match="--threads must be >= 1"):
            threads.configure(0)
    finally:
        threads.reset()
        torch.set_num_threads(old)
        if saved is not None:
            threads.configure(saved.threads)


def test_a_free_core_choice_is_measured_again_except_inside_hold(monkeypatch):
    import torch

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    old, saved = torch.get_num_threads(), threads.current()
    free = iter([(2, 0.9), (2, 2.0), (2, 0.9)])  # busy, then quiet, then busy again
    monkeypatch.setattr(threads, "free_cores", lambda *a, **k: next(free))
    try:
        threads.reset()
        assert threads.configure(why="collection").threads == 1  # another job held a core
        assert threads.configure(why="training").threads == 2  # it ended: the next stage sees it
        with threads.hold():  # training's fit: a nested evaluation keeps the trainer's threads
            assert threads.configure(why="evaluation").threads == 2
        assert threads.configure(why="evaluation").threads == 1
    finally:
        threads.reset()
        torch.set_num_threads(old)
        if saved is not None:
            threads.configure(saved.threads)


def test_omp_num_threads_wins_over_the_free_cores():
    code = "import panoptes.threads as t, torch; c = t.configure(); print(c.reason, c.threads, torch.get_num_threads())"
    assert python(code, OMP_NUM_THREADS="1") == "OMP_NUM_THREADS 1 1"
    reason, n, torch_n = python(code).rsplit(" ", 2)
    assert reason == "free cores" and n == torch_n and 1 <= int(n) <= len(os.sched_getaffinity(0))


def test_importing_panoptes_leaves_the_openmp_wait_policy_to_the_user():
    # a PASSIVE default made training about 30 % slower on a quiet machine (docs/lessons.md);
    # the thread count follows the load instead (``govern``)
    code = "import os, panoptes, torch; print(os.environ.get('OMP_WAIT_POLICY', '-'))"
    assert python(code) == "-"
    assert python(code, OMP_WAIT_POLICY="PASSIVE") == "PASSIVE"


IDLE_CPU = """
import panoptes, time, torch
torch.set_num_threads(2)
a = torch.randn(512, 512)
for _ in range(20):
    a @ a  # parallel regions: the OpenMP workers exist now
t0, c0 = time.perf_counter(), time.process_time()
time.sleep(0.5)  # the workers have nothing to do: spinning shows as CPU time
print(f"{(time.process_time() - c0) / (time.perf_counter() - t0):.3f}")
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs for an OpenMP worker thread")
def test_idle_openmp_workers_sleep_after_a_bounded_spin():
    default = float(python(IDLE_CPU))  # GNU OpenMP's default: a few ms of spinning, then sleep
    active = float(python(IDLE_CPU, OMP_WAIT_POLICY="ACTIVE"))  # the contrast: the same check can fail
    assert default < 0.05, f"idle torch used {default:.2f} of a core with the default wait policy"
    assert active > 0.2, f"ACTIVE spinning not seen ({active:.2f}): does torch still read OMP_WAIT_POLICY?"


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs")
def test_the_governor_drops_a_thread_when_another_process_takes_a_core_and_takes_it_back(monkeypatch):
    """Real /proc/stat: a busy process arriving mid-stage moves a free-core choice of 2 threads to 1
    at the next look; our own busy main thread does not count as another process; once the other
    process ends, two looks in a row bring the second thread back."""
    import torch

    usable, free = threads.free_cores(sample_s=0.5)
    if free < usable - 0.3:  # the check measures other processes: it needs them quiet to begin with
        pytest.skip(f"other processes use {usable - free:.1f} cores: the governor would rightly drop a thread")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    old, saved = torch.get_num_threads(), threads.current()
    cpus = set(sorted(os.sched_getaffinity(0))[:2])
    before = os.sched_getaffinity(0)
    monkeypatch.setattr(threads, "usable_cpus", lambda: sorted(cpus))
    monkeypatch.setattr(threads, "free_cores", lambda *a, **k: (2, 2.0))
    try:
        os.sched_setaffinity(0, cpus)
        threads.reset()
        assert threads.configure(why="training").threads == 2
        gov = threads.Governor(every_s=0.0)
        gov.poll()  # the first look only marks
        assert gov.poll() is None  # and a look over less than MIN_WINDOW_S waits
        _spin(0.6)  # we use a core ourselves: that is not another process's load
        assert gov.poll() is None and torch.get_num_threads() == 2
        with busy_processes(1, settle_s=0.05) as pids:
            os.sched_setaffinity(pids[0], cpus)
            time.sleep(0.6)
            assert gov.poll() == 1 and torch.get_num_threads() == 1, gov.changes
            assert threads.current().threads == 1
        time.sleep(0.4)
        assert gov.poll() is None  # one quiet look is not enough
        time.sleep(0.4)
        assert gov.poll() == 2 and torch.get_num_threads() == 2, gov.changes
        assert [(a, b) for a, b, _ in gov.changes] == [(2, 1), (1, 2)]
        threads.reset()
        threads.configure(1)  # an explicit choice is never moved
        gov.poll(force=True)
        with busy_processes(1, settle_s=0.3):
            assert gov.poll(force=True) is None and torch.get_num_threads() == 1
    finally:
        os.sched_setaffinity(0, before)
        threads.reset()
        torch.set_num_threads(old)
        if saved is not None:
            threads.configure(saved.threads)


def test_busy_processes_run_for_the_block_only_and_are_not_our_children():
    with busy_processes(2, settle_s=0.1) as pids:
        assert len(pids) == 2
        for pid in pids:
            os.kill(pid, 0)  # alive
        assert not set(pids) & set(procfs.descendants(os.getpid()))  # another job's load, not ours
    for pid in pids:
        assert (
            not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z"
        )
