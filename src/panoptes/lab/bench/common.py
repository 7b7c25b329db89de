"""What every benchmark shares: the figure format, timing with repeats, the machine, isolation.

A figure is one JSON line on stdout::

    {"bench": "inference", "figure": "chunk_s", "variant": "engine", "unit": "s", "median": 1.9,
     "q1": 1.8, "q3": 2.1, "min": 1.7, "max": 2.4, "repeats": 5, "machine": {...}, "threads": 2,
     "config": {...}, "ratio": {...}, "target": {...}}

``median`` with the interquartile range (``q1``, ``q3``) and ``min``/``max`` over ``repeats``;
``ratio`` compares it with the naive baseline measured in the same run (and with a published
reference where there is one); ``target`` says what is asked of the figure and whether it is met. Progress goes
to stderr, so stdout stays machine-readable.

Machines shared with other work are noisy: variants are timed **interleaved** (A, B, A, B, ...) so a
slow spell hits all of them alike, and ratios of medians are what to compare across machines.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import platform
import resource
import signal
import statistics
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from queue import Empty
from typing import Any

import numpy as np

from panoptes import procfs


def log(message: str) -> None:
    print(f"[bench] {message}", file=sys.stderr, flush=True)


CONTEND = 0  # set by the command line while --contend N processes run
EMITTED: list[dict[str, Any]] | None = None  # set by the command line (--record): every figure emitted
CONTEND_AFTER = 0.0  # seconds into the run they started (--contend-after)


# ---- the machine --------------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    """CPU model, cores, AMX, accelerator and library versions (what a figure depends on)."""
    import torch

    from panoptes.cpu import cpu_model, cpuinfo

    model = cpu_model()
    info: dict[str, Any] = {
        "cpu": model or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "amx_bf16": " amx_bf16" in cpuinfo(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "contend": CONTEND,  # busy processes this bench started beside itself (--contend)
        "contend_after_s": CONTEND_AFTER,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "gomp_spincount": os.environ.get("GOMP_SPINCOUNT", ""),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def threads() -> int:
    import torch

    return torch.get_num_threads()


def set_threads(n: int | None) -> None:
    """``n`` threads, or (None) the free cores: ``panoptes.threads.configure``."""
    from panoptes.threads import configure

    configure(n, why="bench")


@contextmanager
def busy_processes(n: int, settle_s: float = 0.5, delay_s: float = 0.0) -> Iterator[list[int]]:
    """``n`` processes spinning one core each (``--contend N``: a stand-in for other work on the
    machine) for the duration of the block; yields their pids. They are started ``settle_s`` before
    the block runs (so a thread choice made in it sees them) and killed after it, whatever happens.

    With ``delay_s`` > 0 they start that long after the block began instead (``--contend-after``:
    other work that arrives while a stage runs, which only ``panoptes.threads.govern`` can follow).

    They are not our children (a launcher starts each and exits), as another user's job would not
    be: ``panoptes.threads`` counts this process's children as its own load."""
    # Each spins until it is killed or this process is gone (a killed bench leaves nothing behind).
    me = os.getpid()
    spin = (
        "import os\nwhile True:\n    for _ in range(1_000_000): pass\n"
        f"    try: os.kill({me}, 0)\n    except ProcessLookupError: break"
    )
    launch = (
        "import subprocess, sys\n"
        f"p = subprocess.Popen([sys.executable, '-c', {spin!r}], start_new_session=True, stdin=subprocess.DEVNULL,"
        " stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\nprint(p.pid)"
    )
    pids: list[int] = []

    def start() -> None:
        for _ in range(n):
            out = subprocess.run([sys.executable, "-c", launch], capture_output=True, text=True, check=True)
            pids.append(int(out.stdout.split()[-1]))
        if delay_s > 0:
            log(f"{n} busy process(es) started, {delay_s:g} s into the run")

    timer = threading.Timer(delay_s, start) if delay_s > 0 and n else None
    try:
        if timer is not None:
            timer.daemon = True
            timer.start()
        else:
            start()
            if pids:
                time.sleep(settle_s)
        yield pids
    finally:
        if timer is not None:
            timer.cancel()
            timer.join()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 5.0
        for pid in pids:  # gone (reaped by whoever adopted it, or a zombie that uses no CPU)
            while time.monotonic() < deadline and _running(pid):
                time.sleep(0.01)


def _running(pid: int) -> bool:
    state = procfs.state(pid)
    return state is not None and state != "Z"


# ---- statistics and figures -----------------------------------------------------------------------------


def summarize(samples: Sequence[float]) -> dict[str, float | int]:
    """Median, quartiles, min, max and count of ``samples``."""
    if not samples:
        raise ValueError("no samples to summarize")
    x = np.asarray(samples, dtype=float)
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    return {
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "min": float(x.min()),
        "max": float(x.max()),
        "repeats": len(x),
    }


@dataclass(kw_only=True)
class Figure:
    bench: str
    figure: str
    unit: str
    samples: Sequence[float]
    variant: str | None = None
    config: dict[str, Any] | None = None
    ratio: dict[str, float] | None = None
    target: dict[str, Any] | None = None
    extra: dict[str, Any] | None = None

    @property
    def median(self) -> float:
        return float(statistics.median(self.samples))

    def record(self) -> dict[str, Any]:
        out: dict[str, Any] = {"bench": self.bench, "figure": self.figure}
        if self.variant is not None:
            out["variant"] = self.variant
        out["unit"] = self.unit
        out.update({k: _round(v) for k, v in summarize(self.samples).items()})
        out["machine"] = machine()
        out["threads"] = threads()
        out["config"] = self.config or {}
        for key in ("ratio", "target", "extra"):
            value = getattr(self, key)
            if value:
                out[key] = {k: _round(v) for k, v in value.items()}
        return out


def _round(v: Any) -> Any:
    if isinstance(v, float):
        return float(f"{v:.5g}")
    return v


def emit(figure: Figure, out=None) -> dict[str, Any]:
    """Print one JSON line for ``figure`` (stdout by default) and return the record."""
    record = figure.record()
    print(json.dumps(record), file=out or sys.stdout, flush=True)
    if EMITTED is not None:
        EMITTED.append(record)
    return record


def target(limit: float, value: float, *, at_most: bool = True, what: str = "") -> dict[str, Any]:
    """``{"what", "limit", "met"}``: ``value <= limit`` (or ``>=`` with ``at_most=False``)."""
    met = value <= limit if at_most else value >= limit
    return {"what": what, ("max" if at_most else "min"): limit, "met": bool(met)}


# ---- timing -----------------------------------------------------------------------------------------------


def interleaved(variants: dict[str, Callable[[int], Any]], repeats: int, warmup: int = 1) -> dict[str, list[float]]:
    """Time each variant ``repeats`` times, round-robin (A, B, A, B, ...); ``fn(i)`` gets the repeat
    index (so variants can be fed the same input at the same repeat). Warm-up calls are not timed."""
    for i in range(warmup):
        for fn in variants.values():
            fn(-1 - i)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for i in range(repeats):
        for name, fn in variants.items():
            start = time.perf_counter()
            fn(i)
            times[name].append(time.perf_counter() - start)
    return times


def peak_rss_mb() -> float:
    """Peak resident memory of this process (``VmHWM``: reset by exec, unlike ``ru_maxrss``, which a
    spawned process inherits from its parent)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _pss_mb(pid: int) -> float:
    """Proportional set size: shared pages split between the processes that share them."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


class MemorySampler:
    """Samples the PSS of this process and all its descendants (DataLoader workers) every ``period_s``
    in a thread; ``peak_mb`` is the largest total seen."""

    def __init__(self, period_s: float = 0.2) -> None:
        import threading

        self.period_s = period_s
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-memory", daemon=True)

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            total = sum(_pss_mb(p) for p in [me, *procfs.descendants(me)])
            self.peak_mb = max(self.peak_mb, total)
            self._stop.wait(self.period_s)

    def __enter__(self) -> MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


# ---- isolation ----------------------------------------------------------------------------------------------


def _isolated_main(queue, fn, kwargs, n_threads) -> None:
    try:
        set_threads(n_threads)
        with MemorySampler() as sampler:
            result = dict(fn(**kwargs) or {})
        result.setdefault("peak_rss_mb", peak_rss_mb())
        result.setdefault("peak_total_pss_mb", sampler.peak_mb)
        queue.put(("ok", result))
    except BaseException:
        queue.put(("error", traceback.format_exc()))


def isolated(fn: Callable[..., dict[str, Any]], timeout_s: float = 3600, **kwargs: Any) -> dict[str, Any]:
    """Run ``fn(**kwargs)`` in a fresh (spawned) process and return its dict, with the process's own
    ``peak_rss_mb`` (its own high-water mark) and ``peak_total_pss_mb`` (sampled, with its child
    processes) added: the memory of one variant, not of everything the bench did before it.
    ``fn`` must be a module-level function; its arguments and result must pickle."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    from panoptes.threads import current

    choice = current()  # a free-core choice is made again in the child (and follows the load there)
    n = None if choice is not None and choice.reason == "free cores" else threads()
    proc = ctx.Process(target=_isolated_main, args=(queue, fn, kwargs, n))
    proc.start()
    try:
        status, payload = queue.get(timeout=timeout_s)
    except Empty as e:  # the child neither answered nor failed within timeout_s
        proc.kill()
        raise RuntimeError(f"{fn.__qualname__} did not finish in {timeout_s:.0f} s in its benchmark process") from e
    proc.join()
    if status != "ok":
        raise RuntimeError(f"{fn.__qualname__} failed in its benchmark process:\n{payload}")
    return payload


def measured(fn: Callable[..., dict[str, Any]], *, isolate: bool = True, **kwargs: Any) -> dict[str, Any]:
    """``isolated(fn, **kwargs)``, or (``isolate=False``: smoke tests) ``fn`` in this process, whose
    peak memory then includes whatever ran before (the figures say ``"isolated": false``)."""
    if isolate:
        return {**isolated(fn, **kwargs), "isolated": True}
    with MemorySampler() as sampler:
        result = dict(fn(**kwargs) or {})
    return {**result, "peak_rss_mb": peak_rss_mb(), "peak_total_pss_mb": sampler.peak_mb, "isolated": False}
