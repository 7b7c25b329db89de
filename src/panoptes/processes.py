"""Child processes that must not outlive their parent (collection and evaluation workers).

A pool worker blocked in a long simulation notices a killed parent only when it next talks to it,
which can take tens of seconds. On Linux the kernel can deliver a signal to a child the moment its
parent dies (``prctl(PR_SET_PDEATHSIG)``); elsewhere a watchdog thread polls the parent's pid.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(poll_s: float = 0.5) -> None:
    """Make this process end when the process that started it ends. Call it first in a worker."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
        if os.getppid() != parent:  # the parent died before the call: the signal will never come
            os._exit(1)
        return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
