"""Engines that run the cells of an experiment matrix (``panoptes.lab.ablations``): one interface, two kinds.

- ``RayEngine``: every cell is a Ray task reserving ``cpus``/``gpus``. With no address (and no
  ``RAY_ADDRESS``) it starts a local Ray sized to ``parallel`` cells at once; with one it joins that
  cluster and Ray's scheduler places the cells on its nodes. Ray is the ``matrix`` extra.
- ``LocalEngine``: the cells in this process, one after another. No start-up cost and signals reach
  the training loop directly; the toy-size tests use it, and it needs nothing installed.

``run(fn, specs)`` yields each cell's result as it finishes (not in submission order on Ray). The cell
function must find on disk what earlier runs finished, so stopping the engine at any point loses at
most the steps since a cell's last resume point. Why Ray and not submitit/SLURM: docs/ablations.md.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

# Environment the cells need on whichever node runs them (rendering without a display).
STOP_GRACE_S = 120  # how long a stopped matrix waits for its cells in flight to save (a paper-size step: seconds)
CELL_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "PYTHONPATH", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")


class Engine(Protocol):
    def describe(self) -> str: ...

    def run(self, fn: Callable[[Any], dict], specs: Iterable[Any]) -> Iterator[dict]: ...


class LocalEngine:
    def describe(self) -> str:
        return "the local engine (in this process, one cell at a time)"

    def run(self, fn: Callable[[Any], dict], specs: Iterable[Any]) -> Iterator[dict]:
        for spec in specs:
            yield fn(spec)


class RayEngine:
    def __init__(self, *, address: str | None = None, parallel: int = 1, cpus: float = 2, gpus: float = 0) -> None:
        if parallel < 1:
            raise ValueError(f"--parallel must be >= 1, got {parallel}")
        if cpus <= 0 or gpus < 0:
            raise ValueError(f"a cell needs cpus > 0 and gpus >= 0, got cpus={cpus}, gpus={gpus}")
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self.parallel, self.cpus, self.gpus = parallel, cpus, gpus

    def describe(self) -> str:
        where = (
            f"the Ray cluster at {self.address}" if self.address else f"a local Ray ({self.parallel} cell(s) at once)"
        )
        return f"{where}, {self.cpus:g} CPU(s) and {self.gpus:g} GPU(s) per cell"

    def _init(self):
        try:
            import ray
        except ImportError as e:
            from panoptes.errors import UserError

            raise UserError("--engine ray needs Ray: pip install -e '.[matrix]' (or use --engine local)") from e
        env = {k: os.environ[k] for k in CELL_ENV if k in os.environ}
        if self.address:
            ray.init(address=self.address, runtime_env={"env_vars": env})
        else:  # a local Ray sized so that exactly `parallel` cells fit; the driver keeps its own core
            ray.init(num_cpus=self.cpus * self.parallel, num_gpus=self.gpus * self.parallel or None,
                     include_dashboard=False, runtime_env={"env_vars": env})  # fmt: skip
        return ray

    def run(self, fn: Callable[[Any], dict], specs: Iterable[Any]) -> Iterator[dict]:
        ray = self._init()
        try:
            remote = ray.remote(num_cpus=self.cpus, num_gpus=self.gpus, max_retries=0)(fn)
            pending = [remote.remote(spec) for spec in specs]
            try:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    yield ray.get(done[0])
            except BaseException:
                # Stop the cells in flight: Ray interrupts each one's main thread, the training loop stops
                # after the step in flight and saves its resume point. Give them the time to do it.
                for ref in pending:
                    ray.cancel(ref)
                ray.wait(pending, num_returns=len(pending), timeout=STOP_GRACE_S)
                raise
        finally:
            ray.shutdown()


def make_engine(
    kind: str, *, address: str | None = None, parallel: int = 1, cpus: float = 2, gpus: float = 0
) -> Engine:
    if kind == "local":
        if address:
            raise ValueError(f"--address {address} needs --engine ray (the local engine runs in this process)")
        return LocalEngine()
    if kind == "ray":
        return RayEngine(address=address, parallel=parallel, cpus=cpus, gpus=gpus)
    raise ValueError(f"unknown engine {kind!r}; known: ['local', 'ray']")
