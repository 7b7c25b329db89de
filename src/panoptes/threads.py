"""How many threads torch uses, chosen from the cores that are actually free, and OpenMP workers
that sleep instead of spinning.

Two facts measured on a 2-core machine with one core kept busy by another process (issue 15): two
torch threads ran training 5x slower than on a quiet machine, one thread only 1.2x slower. OpenMP
workers spin-wait between parallel regions, and a worker whose core is taken holds every barrier
up. So:

- ``quiet_openmp()`` sets ``OMP_WAIT_POLICY=PASSIVE`` (idle workers sleep at once; torch's CPU build
  links GNU OpenMP, ``libgomp``, which reads it) and ``KMP_BLOCKTIME=0`` (the same for Intel's
  OpenMP, should a build link that one), unless the user set them. OpenMP reads them when it is
  loaded, i.e. at ``import torch``: ``panoptes/__init__.py`` calls it, so any ``import panoptes...``
  before torch is in time, and child processes inherit the environment.
- ``configure(n)`` sets torch's thread count: ``n`` when given (``--threads``), else
  ``OMP_NUM_THREADS`` when set (torch already honours it; we leave it), else the free cores:
  ``free_cores()``. An explicit choice (``n`` or ``OMP_NUM_THREADS``) stays for the process, so a
  command-line ``--threads`` wins over the library's own call sites (training, the feature-cache
  build, collection, evaluation). A choice from the free cores is measured again at each call site,
  so a long pipeline (``make demo``) whose first stage ran beside another job does not keep one
  thread after that job ended; inside ``hold()`` (training holds it for its fit, so the closed-loop
  evaluation between epochs cannot change the trainer's threads) the current choice stays.

``free_cores()`` counts the CPUs this process may run on (``sched_getaffinity``, capped by a cgroup
CPU quota) and subtracts what other processes used over a short sample of ``/proc/stat`` (per-CPU
busy time over ``SAMPLE_S``). The load average reacts in minutes and counts waiting processes, not
used cores, so it is only the fallback where ``/proc/stat`` cannot be read. A CPU counts as free when
at least ``FREE_FRACTION`` of it is idle in total; at least one thread is always used.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

log = logging.getLogger(__name__)

SAMPLE_S = 0.25  # how long /proc/stat is sampled
FREE_FRACTION = 0.7  # of a CPU idle for it to count as one free core
WAIT_POLICY_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0"}


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    reason: str  # "explicit", "OMP_NUM_THREADS", "free cores", "kept"
    usable: int  # CPUs this process may use
    free: float  # free cores measured (usable when not measured)


_choice: ThreadChoice | None = None
_held = 0  # > 0 inside hold(): the current choice stays


@contextlib.contextmanager
def hold() -> Iterator[None]:
    """Keep the current thread choice inside the block (nested ``configure`` calls return it)."""
    global _held
    _held += 1
    try:
        yield
    finally:
        _held -= 1


def quiet_openmp() -> None:
    """Default the OpenMP wait policy to passive (see the module doc); the user's settings win."""
    for key, value in WAIT_POLICY_ENV.items():
        os.environ.setdefault(key, value)


def usable_cpus() -> list[int]:
    """The CPUs this process may run on, at most as many as a cgroup v2 CPU quota allows."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    quota = _cgroup_quota()
    if quota is not None and quota < len(cpus):
        cpus = cpus[: max(1, math.floor(quota))]
    return cpus


def _cgroup_quota() -> float | None:
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            limit, period = f.read().split()[:2]
    except (OSError, ValueError):
        return None
    return None if limit == "max" else int(limit) / int(period)


def _cpu_times() -> dict[int, tuple[int, int]]:
    """cpu index -> (busy, total) jiffies from /proc/stat."""
    out = {}
    with open("/proc/stat") as f:
        for line in f:
            name, *fields = line.split()
            if not name.startswith("cpu") or name == "cpu":
                continue
            v = [int(x) for x in fields[:8]]  # user nice system idle iowait irq softirq steal
            idle = v[3] + v[4]
            out[int(name[3:])] = (sum(v) - idle, sum(v))
    return out


def free_cores(sample_s: float = SAMPLE_S) -> tuple[int, float]:
    """(usable CPUs, free cores measured): idle time summed over the usable CPUs during ``sample_s``.
    Falls back to usable minus the 1-minute load average where /proc/stat is unreadable."""
    cpus = usable_cpus()
    try:
        a = _cpu_times()
        time.sleep(sample_s)
        b = _cpu_times()
    except (OSError, ValueError):
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
        return len(cpus), max(0.0, len(cpus) - load)
    idle = 0.0
    for c in cpus:
        if c in a and c in b:
            busy, total = b[c][0] - a[c][0], b[c][1] - a[c][1]
            idle += 1.0 - busy / total if total > 0 else 1.0
    if len(cpus) > len(a):  # a quota below the affinity: the idle of the whole set, capped
        idle = min(idle, float(len(cpus)))
    return len(cpus), idle


def auto_threads(usable: int, free: float) -> int:
    """Threads for ``free`` free cores out of ``usable``: a core counts when at least
    ``FREE_FRACTION`` of it is idle; at least 1, at most ``usable``."""
    return max(1, min(usable, math.floor(free + 1.0 - FREE_FRACTION)))


def configure(n: int | None = None, *, why: str = "") -> ThreadChoice:
    """Set torch's thread count (see the module doc) and return the choice. ``why`` names the caller
    in the log line."""
    global _choice
    import torch

    if n is not None:
        if n < 1:
            raise ValueError(f"--threads must be >= 1, got {n}")
        _choice = ThreadChoice(n, "explicit", len(usable_cpus()), float("nan"))
        torch.set_num_threads(n)
    elif _choice is not None and (_choice.reason != "free cores" or _held):
        return _choice
    elif os.environ.get("OMP_NUM_THREADS"):
        _choice = ThreadChoice(torch.get_num_threads(), "OMP_NUM_THREADS", len(usable_cpus()), float("nan"))
    else:
        usable, free = free_cores()
        _choice = ThreadChoice(auto_threads(usable, free), "free cores", usable, free)
        torch.set_num_threads(_choice.threads)
    log.info(
        "torch threads %d (%s; %d usable CPUs, %.2f free)%s",
        _choice.threads,
        _choice.reason,
        _choice.usable,
        _choice.free,
        f" for {why}" if why else "",
    )
    return _choice


def current() -> ThreadChoice | None:
    """The choice made in this process (None before the first ``configure``)."""
    return _choice


def reset() -> None:
    """Forget the choice (tests; a long-lived process that wants to measure the free cores again)."""
    global _choice
    _choice = None


def add_argument(parser) -> None:
    """``--threads N`` on a command (train, sim collect, sim eval, bench)."""
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: OMP_NUM_THREADS when set, else the cores free at the start)",
    )


def from_args(args, why: str = "") -> ThreadChoice | None:
    """``configure(args.threads)`` when the command line gave it (the library's call sites keep it)."""
    n = getattr(args, "threads", None)
    return configure(n, why=why) if n is not None else None
