"""How many threads torch uses, chosen from the cores that are actually free, and changed while a
long stage runs when another process takes a core or gives one back.

On a 2-core machine with one core kept busy by another process, two torch threads ran training
several times slower than on a quiet machine, one thread only a little slower. An OpenMP worker whose
core is taken holds every barrier up, and GNU OpenMP's workers spin for a while (``GOMP_SPINCOUNT``)
before they sleep. Making them sleep at once (``OMP_WAIT_POLICY=PASSIVE``) helps the contended case
but costs about 30 % on a quiet machine (docs/lessons.md). So the wait policy is left to OpenMP (the
user may still set it), and the thread count follows the load instead:

- ``configure(n)`` sets torch's thread count: ``n`` when given (``--threads``), else
  ``OMP_NUM_THREADS`` when set (torch already honours it; we leave it), else the free cores:
  ``free_cores()``. An explicit choice (``n`` or ``OMP_NUM_THREADS``) stays for the process, so a
  command-line ``--threads`` wins over the library's own call sites (training, the feature-cache
  build, collection, evaluation). A choice from the free cores is measured again at each call site,
  so a long pipeline (``make demo``) whose first stage ran beside another job does not keep one
  thread after that job ended; inside ``hold()`` (training holds it for its fit, so the closed-loop
  evaluation between epochs cannot change the trainer's threads) the current choice stays.
- ``govern()``, called from the long loops (every training batch, every feature-cache chunk, every
  runner tick, every collected episode), looks at most every ``GOVERN_EVERY_S`` at what *other*
  processes used of the usable CPUs since its last look (``/proc/stat`` busy time less this
  process's and its children's own CPU time, so our own spinning workers do not count), and moves a
  free-core choice to the threads that fit: down at once (a taken core makes spinning workers
  expensive within one step), up only after two looks in a row agree (no flapping). An explicit
  choice is never changed.

``free_cores()`` counts the CPUs this process may run on (``sched_getaffinity``, capped by a cgroup
CPU quota) and subtracts what other processes used over a short sample of ``/proc/stat`` (busy time
over ``SAMPLE_S`` less this process's and its children's own, the rule ``govern()`` uses). The load
average reacts in minutes and counts waiting processes, not used cores, so it is only the fallback
where ``/proc/stat`` cannot be read. A CPU counts as free when
at least ``FREE_FRACTION`` of it is idle in total; at least one thread is always used.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from panoptes import procfs

log = logging.getLogger(__name__)

SAMPLE_S = 0.25  # how long /proc/stat is sampled
FREE_FRACTION = 0.7  # of a CPU idle for it to count as one free core
GOVERN_EVERY_S = 2.0  # how often govern() looks at the other processes' CPU use
MIN_WINDOW_S = 0.3  # a shorter look is mostly jiffy rounding (/proc/stat counts in 10 ms ticks)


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


Sample = tuple[dict[int, tuple[int, int]], int]  # (per-CPU (busy, total) jiffies, own jiffies)


def _sample() -> Sample:
    return _cpu_times(), own_cpu_jiffies()


def _others_cores(cpus: list[int], before: Sample, after: Sample) -> float | None:
    """Cores' worth of CPU that *other* processes used on ``cpus`` between two samples: busy time less
    this process's and its children's own (ours is not another job's load). None over no time."""
    (ta, own_a), (tb, own_b) = before, after
    seen = [c for c in cpus if c in ta and c in tb]
    total = sum(tb[c][1] - ta[c][1] for c in seen)
    if total <= 0:
        return None
    busy = sum(tb[c][0] - ta[c][0] for c in seen)
    return max(0.0, busy - max(0, own_b - own_a)) / (total / len(seen))


def free_cores(sample_s: float = SAMPLE_S) -> tuple[int, float]:
    """(usable CPUs, free cores measured): the usable CPUs less what other processes used of them
    during ``sample_s``. Falls back to usable minus the 1-minute load average where /proc/stat is
    unreadable."""
    cpus = usable_cpus()
    try:
        a = _sample()
        time.sleep(sample_s)
        b = _sample()
    except (OSError, ValueError):
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
        return len(cpus), max(0.0, len(cpus) - load)
    others = _others_cores(cpus, a, b)
    return len(cpus), float(len(cpus)) if others is None else max(0.0, len(cpus) - others)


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
    global _choice, _governor
    _choice = None
    _governor = None


# ---- following the load while a stage runs -------------------------------------------------------------


def own_cpu_jiffies() -> int:
    """CPU time (clock ticks, the unit of /proc/stat) of this process's threads, its live children,
    and the children it has reaped (so a worker that exits between two looks does not turn its CPU
    time into another process's load)."""
    t = os.times()
    total = round((t.children_user + t.children_system) * os.sysconf("SC_CLK_TCK"))
    for pid in (os.getpid(), *procfs.descendants(os.getpid())):
        try:
            fields = procfs.stat_fields(pid)
            total += int(fields[procfs.UTIME]) + int(fields[procfs.STIME])
        except (OSError, ValueError, IndexError):
            continue
    return total


@dataclass
class Governor:
    """Moves a free-core thread choice with the other processes' load (see the module doc)."""

    every_s: float = GOVERN_EVERY_S
    _mark: tuple[float, Sample] | None = None  # (monotonic s, the sample then)
    _up_votes: int = 0
    changes: list[tuple[int, int, float]] = field(default_factory=list)  # (from, to, other processes' cores)

    def poll(self, *, force: bool = False) -> int | None:
        """Look (when ``every_s`` has passed, or ``force``; never over less than ``MIN_WINDOW_S``)
        and change torch's threads if the load says so. Returns the new thread count when it
        changed, else None."""
        global _choice
        if _choice is None or _choice.reason != "free cores":
            return None
        now = time.monotonic()
        if self._mark is not None and now - self._mark[0] < (
            MIN_WINDOW_S if force else max(self.every_s, MIN_WINDOW_S)
        ):
            return None
        cpus = usable_cpus()
        try:
            sample = _sample()
        except (OSError, ValueError):
            return None
        mark, self._mark = self._mark, (now, sample)
        others = None if mark is None else _others_cores(cpus, mark[1], sample)
        if others is None:
            return None
        free = max(0.0, len(cpus) - others)
        want = auto_threads(len(cpus), free)
        import torch

        have = torch.get_num_threads()
        if want > have:
            self._up_votes += 1
            if self._up_votes < 2:
                return None
        self._up_votes = 0
        if want == have:
            return None
        torch.set_num_threads(want)
        _choice = ThreadChoice(want, "free cores", len(cpus), free)
        self.changes.append((have, want, round(others, 2)))
        log.info(
            "torch threads %d -> %d: other processes used %.2f of %d CPUs over the last %.1f s",
            have,
            want,
            others,
            len(cpus),
            now - mark[0],
        )
        return want


_governor: Governor | None = None


def governor_changes() -> list[tuple[int, int, float]]:
    """What ``govern()`` changed in this process: (threads before, after, other processes' cores)."""
    return list(_governor.changes) if _governor is not None else []


def govern() -> int | None:
    """Called from the long loops: the process's ``Governor.poll()`` (cheap when not due)."""
    global _governor
    if _choice is None or _choice.reason != "free cores":
        return None
    if _governor is None:
        _governor = Governor()
    return _governor.poll()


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
