"""What Linux's ``/proc`` says about a process: the fields of ``/proc/PID/stat`` and the live
descendants of a process. Callers choose their own answer where ``/proc`` is not there.

``/proc/PID/stat`` holds the command name in parentheses, and the name may itself hold spaces and
parentheses, so the fields are split after its last ``)``. ``stat_fields(pid)[i]`` is field ``i + 3``
of proc(5): the state first.
"""

from __future__ import annotations

import os

# Indices into stat_fields(), i.e. proc(5)'s field numbers less 3.
STATE = 0  # (3) R running, S sleeping, D disk wait, Z zombie, T stopped, X dead...
UTIME = 11  # (14) user-mode CPU time, clock ticks
STIME = 12  # (15) kernel-mode CPU time, clock ticks
STARTTIME = 19  # (22) start time after boot, clock ticks


def stat_fields(pid: int) -> list[str]:
    """The fields of ``/proc/PID/stat`` after the command name. Raises ``OSError``
    (``FileNotFoundError`` when the process or ``/proc`` does not exist) and ``ValueError`` when the
    text has no command name."""
    with open(f"/proc/{pid}/stat") as f:
        text = f.read()
    head, paren, tail = text.rpartition(")")
    if not paren:
        raise ValueError(f"/proc/{pid}/stat has no command name: {text[:80]!r}")
    return tail.split()


def state(pid: int) -> str | None:
    """The one-letter state of ``pid`` (``STATE``), or None when it cannot be read (no such process,
    no ``/proc``)."""
    try:
        fields = stat_fields(pid)
    except (OSError, ValueError):
        return None
    return fields[STATE] if fields else None


def descendants(pid: int) -> list[int]:
    """Live descendants of ``pid`` (data-loader workers, render processes), from
    ``/proc/PID/task/TID/children``; empty where the kernel does not provide it."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    kids = [int(x) for x in f.read().split()]
            except (OSError, ValueError):
                continue
            out += kids
            todo += kids
    return out
