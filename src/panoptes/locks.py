"""One folder, one process: an exclusive OS lock on a folder, refused with the holder's pid.

A dataset folder (``data/writer.py``), a training run folder (``training/fit.py``) and an evaluation's
result folder (``sim/evaluate.py``) are each written by one process at a time. ``FolderLock`` takes a
non-blocking ``fcntl.flock`` on the folder itself (no file is added to it); the kernel drops it when
the process dies, SIGKILL included, so there is never a stale lock to clean up. Users in the same
process share the lock (a dataset opened by two writers of one collection, an evaluation run by a
training callback). A forked child (a DataLoader worker) closes its inherited copies at once: it
never holds a folder, so a worker outliving a killed parent for a moment does not block the next
run, and ``/proc/locks`` names the process that took the lock.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from panoptes.errors import BusyError


class FolderLock:
    """An exclusive ``flock`` on a folder, counted per process; ``release`` once per ``acquire``."""

    _held: dict[Path, FolderLock] = {}
    _fork_hook = False

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self.fd, self.users = path, fd, 0

    @classmethod
    def acquire(cls, root: Path, *, busy: str, hint: str) -> FolderLock:
        """Lock ``root`` (an existing folder) or raise ``BusyError``: ``busy`` is the message, in which
        ``{root}`` and ``{holder}`` (``pid N`` of the other process) are filled in; ``hint`` says what to do."""
        key = Path(root).resolve()
        lock = cls._held.get(key)
        if lock is None:
            if not cls._fork_hook:
                os.register_at_fork(after_in_child=cls._forget_in_child)
                cls._fork_hook = True
            fd = os.open(key, os.O_RDONLY | os.O_DIRECTORY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = lock_holder(os.fstat(fd).st_ino)
                os.close(fd)
                raise BusyError(busy.format(root=root, holder=holder), hint=hint) from None
            lock = cls._held[key] = cls(key, fd)
        lock.users += 1
        return lock

    @classmethod
    def _forget_in_child(cls) -> None:
        for lock in cls._held.values():
            os.close(lock.fd)  # the parent's descriptor keeps the lock
            lock.users = 0
        cls._held.clear()

    def release(self) -> None:
        if self.users == 0:
            return
        self.users -= 1
        if self.users == 0:
            self._held.pop(self.path, None)
            os.close(self.fd)  # closing the last descriptor releases the flock

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_holder(inode: int) -> str:
    """``pid N`` of the process holding a flock on ``inode``, from ``/proc/locks`` (Linux)."""
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return "pid unknown"
    for line in lines:
        parts = line.split()
        if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5].rsplit(":", 1)[-1] == str(inode):
            return f"pid {parts[4]}"
    return "pid unknown"
