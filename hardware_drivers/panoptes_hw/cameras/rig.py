"""All cameras of the robot as one ``FrameSource``: capture processes, their supervisor, and the
reader that turns shared memory into ``Frame`` records with a valid flag.

A frame is invalid when there is none yet, its capture process is dead, it is older than
``max_age_s``, the newest read failed, or it is darker than the camera's ``min_mean_intensity``.
Dead capture processes restart on their own (after ``restart_backoff_s``); one that stops
answering for ``stall_restart_s`` (a hung USB read) is killed and restarted.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import re
import threading
import time
from collections import deque
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from panoptes.errors import UserError
from panoptes.interfaces import Frame
from panoptes_hw.cameras.capture import EXIT_OPEN_FAILED, CaptureSpec, CaptureStatus, capture_main
from panoptes_hw.cameras.config import CameraRigConfig, CameraSourceKind, StartMethod
from panoptes_hw.cameras.shm import FLAG_DARK, FrameStore, TornRead
from panoptes_hw.cameras.sources import camera_sources

logger = logging.getLogger(__name__)


class FrameProblem(StrEnum):
    OK = "ok"
    NO_FRAME = "no frame yet"
    PROCESS_DEAD = "capture process dead"
    STALE = "frame too old"
    READ_FAILED = "read failed"
    DARK = "too dark"
    TORN = "frame kept changing during the copy"


class CameraDeviceMissing(UserError, FileNotFoundError):
    """A configured camera device does not exist."""


class CameraStartError(UserError, RuntimeError):
    """A camera did not deliver its first frame."""


@dataclass(frozen=True, kw_only=True, slots=True)
class CameraStats:
    camera: str
    alive: bool
    status: str
    restarts: int
    frames: int  # frames published since the rig started
    capture_fps: float
    read_failures: int
    black_frames: int
    deliveries: int  # frames handed out by latest_frames
    invalid_deliveries: int
    age_p50_s: float
    age_p99_s: float
    last_problem: FrameProblem

    @property
    def dropout_rate(self) -> float:
        return self.invalid_deliveries / self.deliveries if self.deliveries else 0.0


def v4l_devices() -> list[str]:
    out = []
    for d in ("/dev/v4l/by-path", "/dev/v4l/by-id"):
        if Path(d).is_dir():
            out += sorted(str(p) for p in Path(d).iterdir())
    return out


class CameraRig:
    """``FrameSource`` over one capture process per camera. Use as a context manager."""

    SUPERVISE_PERIOD_S = 0.05

    def __init__(self, config: CameraRigConfig) -> None:
        if not config.devices:
            raise ValueError("the camera rig needs at least one camera")
        self.config = config
        self._cams = list(config.devices)
        n = len(self._cams)
        self._store: FrameStore | None = None
        self._ctx = None
        self._procs: list[mp.process.BaseProcess | None] = [None] * n
        self._alive = [False] * n
        self._lives = [0] * n
        self._restarts = [0] * n
        self._restart_at = [0.0] * n
        self._last_exit: list[int | None] = [None] * n
        self._open = []  # each camera's source factory (camera_sources), looked up in connect()
        self._open_errors = None  # the capture processes' SimpleQueue of (slot, why it did not open)
        self._open_error: list[str | None] = [None] * n  # the latest reason per camera
        self._deliveries = [0] * n
        self._invalid = [0] * n
        self._ages = [deque(maxlen=600) for _ in range(n)]
        self._last_problem = [FrameProblem.NO_FRAME] * n
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._supervisor: threading.Thread | None = None

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self._cams]

    # ---- lifecycle ----------------------------------------------------------------------------
    def check_devices(self) -> None:
        unstable = [
            c.name for c in self._cams if c.source is CameraSourceKind.V4L and re.fullmatch(r"/dev/video\d+", c.device)
        ]
        if unstable:
            logger.warning(
                "cameras %s are named /dev/videoN, whose numbers change between boots and replugs; name them by "
                "/dev/v4l/by-path/... (see hardware_drivers/README.md, 'Naming devices')",
                unstable,
            )
        missing = [c for c in self._cams if c.source is CameraSourceKind.V4L and not Path(c.device).exists()]
        if missing:
            present = v4l_devices()
            raise CameraDeviceMissing(
                "configured camera device(s) not found: "
                + ", ".join(f"{c.name} -> {c.device}" for c in missing)
                + f". V4L devices present: {present or 'none'}. Plug the camera in (check its USB card), or fix the "
                "path in the config; `ls -l /dev/v4l/by-path` lists the stable names."
            )

    def connect(self, wait: bool = True) -> None:
        self.check_devices()
        self._open = [camera_sources.get(c.source.value) for c in self._cams]
        self._store = FrameStore([c.output_shape for c in self._cams])
        method = self.config.start_method
        self._ctx = mp.get_context(method.value)
        if method is StartMethod.FORKSERVER:
            # imported once in the fork server, not once per camera
            self._ctx.set_forkserver_preload(["cv2", "panoptes_hw.cameras.capture", "panoptes_hw.cameras.fake"])
        self._open_errors = self._ctx.SimpleQueue()
        self._stop.clear()
        try:
            for k in range(len(self._cams)):
                self._spawn(k)
            self._supervisor = threading.Thread(target=self._supervise, name="camera-supervisor", daemon=True)
            self._supervisor.start()
            if wait:
                self.wait_ready(self.config.ready_timeout_s)
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        self._stop.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=2.0)
            self._supervisor = None
        store = self._store
        if store is not None:
            for s in store.slots:
                s.set("stop", 1)
        deadline = time.monotonic() + 1.0
        for p in self._procs:
            if p is not None:
                p.join(timeout=max(0.0, deadline - time.monotonic()))
        for p in self._procs:
            if p is not None and p.is_alive():
                p.kill()
                p.join(timeout=1.0)
        self._procs = [None] * len(self._cams)
        self._alive = [False] * len(self._cams)
        if self._open_errors is not None:
            self._open_errors.close()
            self._open_errors = None
        if store is not None:
            store.close()
            self._store = None

    def __enter__(self) -> CameraRig:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def wait_ready(self, timeout_s: float) -> None:
        """Block until every camera has published a frame."""
        assert self._store is not None
        deadline = time.monotonic() + timeout_s
        while True:
            waiting = [k for k, s in enumerate(self._store.slots) if s.get("latest") < 0]
            if not waiting:
                return
            failed = [k for k in waiting if self._last_exit[k] == EXIT_OPEN_FAILED]
            if failed or time.monotonic() > deadline:
                ks = failed or waiting
                detail = ", ".join(
                    f"{self._cams[k].name} ({self._cams[k].device or self._cams[k].source.value}: "
                    f"{CaptureStatus(int(self._store.slots[k].get('status'))).name.lower()}, "
                    f"exit code {self._last_exit[k]}"
                    + (f": {self._open_error[k]}" if k in failed and self._open_error[k] else "")
                    + ")"
                    for k in ks
                )
                raise CameraStartError(
                    f"camera(s) gave no frame within {timeout_s:.1f} s: {detail}. Check that no other program holds "
                    "the device, the USB bandwidth (MJPG, at most ~5 cameras per USB controller), and the cable."
                )
            time.sleep(0.02)

    def _spawn(self, k: int) -> None:
        assert self._store is not None and self._ctx is not None
        slot = self._store.slots[k]
        slot.set("status", CaptureStatus.STARTING)
        slot.set("heartbeat", time.monotonic())
        spec = CaptureSpec(
            camera=self._cams[k],
            index=k,
            shm_name=self._store.name,
            shapes=tuple(tuple(s) for s in self._store.shapes),
            life=self._lives[k],
            max_consecutive_failures=self.config.max_consecutive_failures,
            owner_pid=os.getpid(),
            open_errors=self._open_errors,
            open_source=self._open[k],
        )
        p = self._ctx.Process(target=capture_main, args=(spec,), name=f"capture-{self._cams[k].name}", daemon=True)
        p.start()
        self._procs[k] = p
        self._lives[k] += 1
        self._alive[k] = True

    def _supervise(self) -> None:
        while not self._stop.wait(self.SUPERVISE_PERIOD_S):
            assert self._store is not None
            now = time.monotonic()
            for k, p in enumerate(self._procs):
                name = self._cams[k].name
                if p is None:
                    if now >= self._restart_at[k] and not self._stop.is_set():
                        self._spawn(k)
                    continue
                if not p.is_alive():
                    p.join(timeout=0)
                    # the reason is in the pipe before the process exits: read it before the exit
                    # code is published, so wait_ready never sees one without the other
                    self._read_open_errors()
                    self._alive[k] = False
                    self._last_exit[k] = p.exitcode
                    self._restarts[k] += 1
                    self._restart_at[k] = now + self.config.restart_backoff_s
                    self._procs[k] = None
                    if p.exitcode == EXIT_OPEN_FAILED:
                        logger.warning("camera %s: could not open (%s); restarting", name, self._open_error[k])
                    else:
                        logger.warning("camera %s: capture process exited (code %s); restarting", name, p.exitcode)
                    continue
                slot = self._store.slots[k]
                silent = now - slot.get("heartbeat")
                if (
                    int(slot.get("status")) in (CaptureStatus.RUNNING, CaptureStatus.OPENING)
                    and silent > self.config.stall_restart_s
                ):
                    logger.warning("camera %s: capture process silent for %.1f s; killing it", name, silent)
                    self._alive[k] = False
                    p.kill()

    def _read_open_errors(self) -> None:
        """Move the capture processes' reasons for failed opens into ``_open_error`` (supervisor
        thread only: the one reader of the queue)."""
        queue = self._open_errors
        while queue is not None and not queue.empty():
            k, reason = queue.get()
            self._open_error[k] = reason

    # ---- reading ------------------------------------------------------------------------------
    def latest_frames(self) -> list[Frame]:
        """``FrameSource``: the newest frame of every camera, copied, with its valid flag."""
        store = self._store
        if store is None:
            raise RuntimeError("camera rig is not connected; call connect() first")
        frames = []
        now = time.monotonic()
        for k, cam in enumerate(self._cams):
            slot = store.slots[k]
            try:
                got = slot.read()
                problem = FrameProblem.OK
            except TornRead:
                got, problem = None, FrameProblem.TORN
            if got is None:
                problem = FrameProblem.NO_FRAME if problem is FrameProblem.OK else problem
                image, ts, seq = np.zeros(cam.output_shape, np.uint8), -1.0, -1
            else:
                image, ts, seq = got.image, got.timestamp, got.seq
                if not self._alive[k]:
                    problem = FrameProblem.PROCESS_DEAD
                elif now - ts > self.config.max_age_s:
                    problem = FrameProblem.STALE
                elif not slot.get("last_read_ok") and slot.get("last_attempt") > ts:
                    problem = FrameProblem.READ_FAILED
                elif got.flags & FLAG_DARK:
                    problem = FrameProblem.DARK
            valid = problem is FrameProblem.OK
            with self._lock:
                self._deliveries[k] += 1
                self._invalid[k] += int(not valid)
                self._last_problem[k] = problem
                if got is not None:
                    self._ages[k].append(now - ts)
            frames.append(Frame(camera=cam.name, timestamp=ts, image=image, valid=valid, seq=seq))
        return frames

    def stats(self) -> list[CameraStats]:
        """Capture rate, failures, restarts and the dropout rate seen by readers, per camera."""
        store = self._store
        out = []
        with self._lock:
            for k, cam in enumerate(self._cams):
                slot = store.slots[k] if store is not None else None
                ages = np.asarray(self._ages[k]) if self._ages[k] else np.array([np.nan])
                interval = slot.get("interval_ewma") if slot is not None else 0.0
                out.append(
                    CameraStats(
                        camera=cam.name,
                        alive=self._alive[k],
                        status=CaptureStatus(int(slot.get("status"))).name.lower() if slot is not None else "stopped",
                        restarts=self._restarts[k],
                        frames=int(slot.get("frames")) if slot is not None else 0,
                        capture_fps=float(1.0 / interval) if interval > 0 else 0.0,
                        read_failures=int(slot.get("read_failures")) if slot is not None else 0,
                        black_frames=int(slot.get("black_frames")) if slot is not None else 0,
                        deliveries=self._deliveries[k],
                        invalid_deliveries=self._invalid[k],
                        age_p50_s=float(np.percentile(ages, 50)),
                        age_p99_s=float(np.percentile(ages, 99)),
                        last_problem=self._last_problem[k],
                    )
                )
        return out
