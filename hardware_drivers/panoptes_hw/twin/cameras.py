"""Twin cameras: the twin renders every camera into its own shared-memory block (one slot per
camera, the same seqlock double buffer as the rig's, ``cameras/shm.py``) and describes it in
``cameras.json``; a capture process with ``source: twin`` reads its camera's slot as it would read
a V4L device, so the frames reach the rig's shared memory, the rig's health checks and the policy
through the unchanged path. Each frame carries the twin's sequence number and the wall-clock
(monotonic) time it was rendered.

Faults: ``stall`` (no new frames for a while: the read blocks, as a hung UVC read does) and
``kill`` (the device is gone: reads fail, reopening fails) per camera.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from panoptes_hw.cameras.config import CameraSourceKind
from panoptes_hw.cameras.shm import FrameStore
from panoptes_hw.cameras.sources import camera_sources

STALLED_UNTIL = "last_attempt"  # slot header fields the twin uses for its fault flags
DEAD = "stop"


class TwinCameraPublisher:
    """The twin's side: one slot per camera, described in ``path`` (cameras.json)."""

    def __init__(self, path: str | Path, cameras: list[str], shape: tuple[int, int, int]) -> None:
        self.path = Path(path)
        self.cameras = list(cameras)
        self.shape = tuple(int(x) for x in shape)
        self.store = FrameStore([self.shape] * len(self.cameras))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        tmp.write_text(json.dumps({"shm": self.store.name, "cameras": self.cameras, "shape": list(self.shape)}))
        tmp.replace(self.path)

    def publish(self, images: np.ndarray, timestamp: float) -> None:
        for k, slot in enumerate(self.store.slots):
            if slot.get(DEAD) or slot.get(STALLED_UNTIL) > timestamp:
                continue
            slot.publish(images[k], timestamp)

    def stall(self, camera: str, seconds: float) -> None:
        self.store.slots[self.cameras.index(camera)].set(STALLED_UNTIL, time.monotonic() + seconds)

    def kill(self, camera: str, dead: bool = True) -> None:
        self.store.slots[self.cameras.index(camera)].set(DEAD, int(dead))

    def close(self) -> None:
        self.path.unlink(missing_ok=True)
        self.store.close()


class TwinCameraControl:
    """The twin's handle on the renderer's cameras (in another process): stall and kill them."""

    def __init__(self, meta_path: str | Path) -> None:
        meta = json.loads(Path(meta_path).read_text())
        self.cameras = list(meta["cameras"])
        self.store = FrameStore.attach(meta["shm"], [tuple(meta["shape"])] * len(self.cameras))

    def stall(self, camera: str, seconds: float) -> None:
        self.store.slots[self.cameras.index(camera)].set(STALLED_UNTIL, time.monotonic() + seconds)

    def kill(self, camera: str, dead: bool = True) -> None:
        self.store.slots[self.cameras.index(camera)].set(DEAD, int(dead))

    def close(self) -> None:
        self.store.close()


class TwinCameraSource:
    """The capture process's side (the camera source ``twin``): BGR frames, blocking
    until the twin renders the next one, like a V4L read."""

    def __init__(self, cam) -> None:
        meta_path = Path(cam.device)
        if not meta_path.exists():
            raise OSError(f"camera {cam.name}: {meta_path} does not exist; is `panoptes hw twin` running?")
        meta = json.loads(meta_path.read_text())
        if cam.name not in meta["cameras"]:
            raise OSError(f"camera {cam.name}: the twin renders only {meta['cameras']}")
        shape = tuple(meta["shape"])
        if shape != (cam.height, cam.width, 3):
            raise OSError(
                f"camera {cam.name}: the twin renders {shape[1]}x{shape[0]}, config says {cam.width}x{cam.height}"
            )
        self.store = FrameStore.attach(meta["shm"], [shape] * len(meta["cameras"]))
        self.slot = self.store.slots[meta["cameras"].index(cam.name)]
        if self.slot.get(DEAD):
            raise OSError(f"camera {cam.name}: the twin's camera is dead")
        self.last_seq = -1
        self.timeout_s = 1.0
        self._last_stamp: float | None = None
        self._interval = 0.0  # seconds between the twin's frames, measured (EWMA)

    # A V4L read sleeps in the kernel until the frame is there; polling the slot every 2 ms from 22
    # capture processes instead cost 11,000 wake-ups a second on the 2 cores the twin shares. So the
    # read sleeps until shortly before the next frame is due (the measured frame interval), then polls.
    DOZE_FRACTION = 0.8
    POLL_S = 0.002

    def read(self) -> tuple[bool, np.ndarray | None, float]:
        now = time.monotonic()
        deadline = now + self.timeout_s
        if self._last_stamp is not None and self._interval > 0:
            wake = self._last_stamp + self.DOZE_FRACTION * self._interval
            if now < wake:
                time.sleep(min(wake, deadline) - now)
        while time.monotonic() < deadline:
            if self.slot.get(DEAD):
                return False, None, time.monotonic()
            frame = self.slot.read()
            if frame is not None and frame.seq != self.last_seq:
                self.last_seq = frame.seq
                self._note_interval(frame.timestamp)
                return True, np.ascontiguousarray(frame.image[:, :, ::-1]), frame.timestamp
            time.sleep(self.POLL_S)
        return False, None, time.monotonic()

    def _note_interval(self, stamp: float) -> None:
        if self._last_stamp is not None:
            dt = stamp - self._last_stamp
            if 0 < dt < self.timeout_s:  # a stall is not the frame rate
                self._interval = dt if self._interval <= 0 else 0.8 * self._interval + 0.2 * dt
        self._last_stamp = stamp

    def close(self) -> None:
        self.store.close()


@camera_sources.register(CameraSourceKind.TWIN.value)
def open_twin_camera(cam, index: int, life: int) -> TwinCameraSource:
    return TwinCameraSource(cam)
