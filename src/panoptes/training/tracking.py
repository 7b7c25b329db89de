"""The MLflow side of a training run: the store created once, a run's owner recorded, and runs whose
process died marked as such.

- ``open_store(uri)``: two processes that open a new sqlite store at once both run MLflow's table
  creation, and one of them crashes. The first creates it under an OS file lock beside the database;
  ``database is locked`` errors are retried.
- Every run records the ``panoptes.pid``, ``panoptes.host`` and ``panoptes.pid_start`` (the process's
  start time, so a reused pid is not mistaken for the owner) of the process that trains it.
- ``sweep_stale_runs()``: on the next start, runs still ``RUNNING`` whose process on this host is gone
  (a SIGKILL, a power cut) are marked ``KILLED``.
"""

from __future__ import annotations

import fcntl
import logging
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from panoptes import procfs
from panoptes.errors import BusyError

log = logging.getLogger(__name__)
T = TypeVar("T")

PID_TAG, HOST_TAG, START_TAG = "panoptes.pid", "panoptes.host", "panoptes.pid_start"
RETRIES = 8


def sqlite_path(uri: str) -> Path | None:
    return Path(uri.removeprefix("sqlite:///")) if uri.startswith("sqlite:///") else None


def is_locked_error(error: BaseException) -> bool:
    return "database is locked" in str(error)


def retry_locked(fn: Callable[[], T], what: str = "the MLflow store") -> T:
    """Run ``fn``, retrying with back-off while sqlite reports ``database is locked`` (another writer's
    transaction); still locked after the last try, a ``BusyError`` that names ``what``."""
    delay, start = 0.05, time.monotonic()
    for attempt in range(RETRIES):
        try:
            return fn()
        except Exception as e:  # sqlalchemy's OperationalError arrives wrapped in MlflowException
            if not is_locked_error(e):
                raise
            if attempt == RETRIES - 1:
                raise BusyError(
                    f"{what} is locked by another process (still after {RETRIES} tries in "
                    f"{time.monotonic() - start:.0f} s)",
                    hint="wait for the other process to finish or stop it, or log to another store "
                    "(tracking.uri=..., --mlflow-uri)",
                ) from None
            log.info("%s is locked by another process; retrying in %.2f s", what, delay)
            time.sleep(delay)
            delay *= 2
    raise AssertionError("unreachable")


def open_store(uri: str, experiment: str | None = None, artifact_location: str | None = None):
    """An ``MlflowClient`` on ``uri`` whose tables (and ``experiment``, when named) exist. For a sqlite
    store this happens while holding ``<db>.lock`` (fcntl, released if the process dies), so two
    processes starting on a new store do not both create the tables or the experiment."""
    from mlflow.tracking import MlflowClient

    path = sqlite_path(uri)
    if path is None:
        client = MlflowClient(tracking_uri=uri)
        _ensure_experiment(client, experiment, artifact_location)
        return client
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            what = f"the MLflow store {path}"
            client = retry_locked(lambda: MlflowClient(tracking_uri=uri), what)  # it reads the tables
            retry_locked(lambda: client.search_experiments(max_results=1), what)  # creates/migrates the tables
            _ensure_experiment(client, experiment, artifact_location, what)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return client


def _ensure_experiment(client, name: str | None, artifact_location: str | None, what: str = "the MLflow store") -> None:
    if name and retry_locked(lambda: client.get_experiment_by_name(name), what) is None:
        retry_locked(lambda: client.create_experiment(name, artifact_location=artifact_location), what)


def process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (clock ticks since boot), or None when it does not exist."""
    try:
        return procfs.stat_fields(pid)[procfs.STARTTIME]
    except (OSError, ValueError):
        return None


def owner_tags(pid: int | None = None) -> dict[str, str]:
    pid = os.getpid() if pid is None else pid
    return {PID_TAG: str(pid), HOST_TAG: socket.gethostname(), START_TAG: str(process_start(pid) or "")}


def owner_alive(tags: dict[str, str]) -> bool | None:
    """Whether the process a run's tags name still runs: None when it ran on another host (unknown)."""
    if tags.get(HOST_TAG) != socket.gethostname() or not tags.get(PID_TAG):
        return None
    start = process_start(int(tags[PID_TAG]))
    return start is not None and start == tags.get(START_TAG, start)


def sweep_stale_runs(client, experiment_name: str) -> list[str]:
    """Mark ``KILLED`` the ``RUNNING`` runs of ``experiment_name`` whose owner process on this host is
    gone; returns their ids."""
    experiment = retry_locked(lambda: client.get_experiment_by_name(experiment_name))
    if experiment is None:
        return []
    runs = retry_locked(
        lambda: client.search_runs([experiment.experiment_id], filter_string="attributes.status = 'RUNNING'")
    )
    stale = []
    for run in runs:
        if owner_alive(run.data.tags) is False:
            retry_locked(lambda rid=run.info.run_id: client.set_terminated(rid, "KILLED"))
            stale.append(run.info.run_id)
            log.warning(
                "MLflow run %s (pid %s) was left RUNNING by a process that is gone: marked KILLED",
                run.info.run_id,
                run.data.tags.get(PID_TAG),
            )
    return stale


def mark_run(client, run_id: str, status: str, reason: str | None = None) -> None:
    """Set a run's final status (``FAILED``, ``KILLED``) now, with the reason as a tag."""
    if reason:
        retry_locked(lambda: client.set_tag(run_id, "panoptes.stop_reason", reason[:500]))
    retry_locked(lambda: client.set_terminated(run_id, status))


def reopen_run(client, run_id: str) -> None:
    """A resumed run: running again, owned by this process."""
    retry_locked(lambda: client.update_run(run_id, status="RUNNING"))
    for k, v in owner_tags().items():
        retry_locked(lambda k=k, v=v: client.set_tag(run_id, k, v))
