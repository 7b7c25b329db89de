"""The capture process: one per camera. It opens the device, reads at the camera's rate, applies the
camera's rotate_180, centre crop and resize once, and publishes each frame with its capture
timestamp into its slot of the shared-memory block.

A failed read is counted and published as such (the reader then marks the camera invalid); after
``max_consecutive_failures`` in a row the process exits so the rig restarts it and the device is
reopened. The process also exits when the rig sets ``stop`` or when the rig's process is gone.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from enum import IntEnum
from multiprocessing.queues import SimpleQueue

import numpy as np

from panoptes import procfs
from panoptes_hw.cameras.config import CameraConfig, CameraSourceKind
from panoptes_hw.cameras.shm import FLAG_BLACK, FLAG_DARK, FrameStore
from panoptes_hw.cameras.sources import SourceFactory, camera_sources

BLACK_MEAN = 8.0  # frames whose mean (sampled) is below this count as black in the statistics
EXIT_OPEN_FAILED = 3
EXIT_READS_FAILED = 4
EXIT_SIZE_MISMATCH = 5


class CaptureStatus(IntEnum):
    STARTING = 0
    OPENING = 1
    RUNNING = 2
    OPEN_FAILED = 3
    READ_FAILING = 4
    SIZE_MISMATCH = 5
    STOPPED = 6


@dataclass(frozen=True)
class CaptureSpec:
    camera: CameraConfig
    index: int  # slot index
    shm_name: str
    shapes: tuple[tuple[int, int, int], ...]
    life: int  # how many times this camera's process was started before
    max_consecutive_failures: int
    owner_pid: int  # the rig's process: when it is gone, so is this one
    open_errors: SimpleQueue  # (slot index, why the source did not open), read by the rig
    open_source: SourceFactory  # the camera's entry in camera_sources, looked up by the rig


class V4LSource:
    """A UVC camera through OpenCV's V4L2 backend (BGR frames)."""

    def __init__(self, cam: CameraConfig) -> None:
        import cv2

        self._cv2 = cv2
        self.cam = cam
        self.cap = cv2.VideoCapture(cam.device, cv2.CAP_V4L2)
        if not self.cap.isOpened():
            raise OSError(f"camera {cam.name}: OpenCV could not open {cam.device}")
        self.cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cam.fourcc))
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, cam.width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cam.height)
        self.cap.set(cv2.CAP_PROP_FPS, cam.fps)
        self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones

    def read(self) -> tuple[bool, np.ndarray | None, float]:
        if not self.cap.grab():
            return False, None, time.monotonic()
        t = time.monotonic()  # the frame has arrived; decoding comes after
        ok, frame = self.cap.retrieve()
        return bool(ok), frame if ok else None, t

    def close(self) -> None:
        self.cap.release()


class FrameTransform:
    """BGR capture -> BGR output: rotate 180, centre crop, resize (in that order), with OpenCV's
    vectorised kernels (a numpy flip-and-copy costs 15x more at 640x480). ``write_rgb`` converts
    to RGB straight into the shared-memory buffer."""

    def __init__(self, cam: CameraConfig) -> None:
        import cv2

        self._cv2 = cv2
        self.cam = cam
        self.out_shape = cam.output_shape

    def __call__(self, bgr: np.ndarray) -> np.ndarray:
        cv2 = self._cv2
        img = bgr
        if self.cam.rotate_180:
            img = cv2.rotate(img, cv2.ROTATE_180)
        if self.cam.crop is not None:
            h, w = self.cam.crop
            top, left = (img.shape[0] - h) // 2, (img.shape[1] - w) // 2
            img = img[top : top + h, left : left + w]
        if self.cam.resize is not None and img.shape[:2] != self.cam.resize:
            img = cv2.resize(img, (self.cam.resize[1], self.cam.resize[0]), interpolation=cv2.INTER_AREA)
        return img

    def write_rgb(self, bgr: np.ndarray, out: np.ndarray) -> None:
        self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB, dst=out)


def process_alive(pid: int) -> bool:
    """True while ``pid`` runs; a zombie (killed, not yet reaped) counts as gone."""
    try:
        state = procfs.stat_fields(pid)[procfs.STATE]
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: fall back to signal 0
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    return state not in ("Z", "X")


@camera_sources.register(CameraSourceKind.V4L.value)
def open_v4l(cam: CameraConfig, index: int, life: int) -> V4LSource:
    return V4LSource(cam)


def capture_main(spec: CaptureSpec) -> None:
    """Entry point of a capture process."""
    import cv2

    cv2.setNumThreads(1)  # one process per camera already; no thread pool in each of them
    store = FrameStore.attach(spec.shm_name, spec.shapes)
    slot = store.slots[spec.index]
    cam = spec.camera
    slot.set("pid", os.getpid())
    slot.set("status", CaptureStatus.OPENING)
    slot.set("heartbeat", time.monotonic())
    try:
        source = spec.open_source(cam, spec.index, spec.life)
    except Exception as e:
        slot.set("status", CaptureStatus.OPEN_FAILED)
        # SimpleQueue writes to its pipe before put() returns, so the reason survives os._exit
        spec.open_errors.put((spec.index, f"{type(e).__name__}: {e}"))
        os._exit(EXIT_OPEN_FAILED)
    transform = FrameTransform(cam)
    failures = 0
    last_publish = None
    slot.set("status", CaptureStatus.RUNNING)
    next_owner_check = 0.0
    try:
        while not slot.get("stop"):
            now = time.monotonic()
            slot.set("heartbeat", now)
            # The parent is a fork server, which outlives the rig while capture processes live, so
            # watch the rig's process itself (a crashed rig must not leave cameras streaming).
            if now > next_owner_check:
                if not process_alive(spec.owner_pid):
                    break
                next_owner_check = now + 0.5
            ok, frame, t = source.read()
            slot.set("last_attempt", t)
            if not ok or frame is None:
                failures += 1
                slot.set("last_read_ok", 0)
                slot.set("read_failures", slot.get("read_failures") + 1)
                if failures >= spec.max_consecutive_failures:
                    slot.set("status", CaptureStatus.READ_FAILING)
                    os._exit(EXIT_READS_FAILED)
                continue
            failures = 0
            if frame.shape[:2] != (cam.height, cam.width):
                slot.set("status", CaptureStatus.SIZE_MISMATCH)
                os._exit(EXIT_SIZE_MISMATCH)
            image = transform(frame)  # BGR
            flags = 0
            mean = float(image[::8, ::8].mean())
            if mean < BLACK_MEAN:
                flags |= FLAG_BLACK
                slot.set("black_frames", slot.get("black_frames") + 1)
            if cam.min_mean_intensity is not None and mean < cam.min_mean_intensity:
                flags |= FLAG_DARK
            slot.publish_with(lambda buf, image=image: transform.write_rgb(image, buf), t, flags)
            slot.set("last_read_ok", 1)
            if last_publish is not None:
                ewma = slot.get("interval_ewma")
                dt = t - last_publish
                slot.set("interval_ewma", dt if ewma <= 0 else 0.9 * ewma + 0.1 * dt)
            last_publish = t
    finally:
        slot.set("status", CaptureStatus.STOPPED)
        source.close()
