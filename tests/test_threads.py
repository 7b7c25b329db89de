"""Thread counts from the free cores, and OpenMP workers that sleep (``panoptes.threads``, issue 15).

The OpenMP checks run in fresh interpreters: the wait policy is read when torch loads OpenMP."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from panoptes import threads
from panoptes.bench.common import busy_processes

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


def test_importing_panoptes_sets_a_passive_wait_policy_unless_the_user_chose():
    code = "import os, panoptes; print(os.environ['OMP_WAIT_POLICY'], os.environ['KMP_BLOCKTIME'])"
    assert python(code) == "PASSIVE 0"
    assert python(code, OMP_WAIT_POLICY="ACTIVE", KMP_BLOCKTIME="200") == "ACTIVE 200"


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
def test_idle_openmp_workers_sleep():
    passive = float(python(IDLE_CPU))
    active = float(python(IDLE_CPU, OMP_WAIT_POLICY="ACTIVE"))  # the contrast: the same check can fail
    assert passive < 0.05, f"idle torch used {passive:.2f} of a core with the passive wait policy"
    assert active > 0.2, f"ACTIVE spinning not seen ({active:.2f}): does torch still read OMP_WAIT_POLICY?"


def test_busy_processes_run_for_the_block_only():
    with busy_processes(2, settle_s=0.1) as pids:
        assert len(pids) == 2
        for pid in pids:
            os.kill(pid, 0)  # alive
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
