"""Fake cameras that run in the same capture processes and shared memory as real ones.

``counter`` frames make tearing and staleness visible: every pixel's blue byte is the frame number
(mod 256) and its red byte encodes the camera index, and a green marker fills the top-left quarter, so a
rotation shows. ``file`` frames loop an image or a video. Faults (stalls, a dying process, black
frames, failed reads) fire at chosen frame numbers of the first ``fault_lives`` process lives.
"""

from __future__ import annotations

import os
import time

import numpy as np

from panoptes_hw.cameras.config import CameraConfig, CameraSourceKind, FakePattern
from panoptes_hw.cameras.sources import camera_sources

DIE_EXIT_CODE = 70  # what a fake camera's process exits with when it "dies"


@camera_sources.register(CameraSourceKind.FAKE.value)
class FakeSource:
    """Yields BGR frames (as OpenCV does) at the configured rate."""

    def __init__(self, cam: CameraConfig, index: int, life: int) -> None:
        assert cam.fake is not None
        self.cam = cam
        self.fake = cam.fake
        self.index = index
        self.faulty = life < self.fake.fault_lives
        self.n = 0
        self._period = 1.0 / cam.fps
        self._next = time.monotonic()
        self._frame = np.zeros((cam.height, cam.width, 3), np.uint8)
        self._base: np.ndarray | None = None
        self._video = None
        self._still: np.ndarray | None = None
        if self.fake.pattern is FakePattern.FILE:
            self._open_file(self.fake.file or "")

    def _open_file(self, path: str) -> None:
        import cv2

        if not os.path.exists(path):
            raise FileNotFoundError(f"fake camera {self.cam.name}: file {path} does not exist")
        still = cv2.imread(path, cv2.IMREAD_COLOR)
        if still is not None:
            self._still = cv2.resize(still, (self.cam.width, self.cam.height))
            return
        self._video = cv2.VideoCapture(path)
        if not self._video.isOpened():
            raise ValueError(f"fake camera {self.cam.name}: {path} is neither an image nor a video OpenCV can read")

    def _in(self, start: int | None, count: int = 1) -> bool:
        return self.faulty and start is not None and start <= self.n < start + count

    def read(self) -> tuple[bool, np.ndarray | None, float]:
        now = time.monotonic()
        if self._next - now > 0:
            time.sleep(self._next - now)
        self._next = max(self._next + self._period, time.monotonic() - self._period)
        f = self.fake
        try:
            if self.faulty and self.n == f.stall_at_frame:
                time.sleep(f.stall_s)
            if self.faulty and self.n == f.die_at_frame:
                os._exit(DIE_EXIT_CODE)
            if self._in(f.fail_at_frame, f.fail_count):
                return False, None, time.monotonic()
            frame = self._make()
            if self._in(f.black_at_frame, f.black_count):
                frame = np.zeros_like(frame)
            return True, frame, time.monotonic()
        finally:
            self.n += 1

    def _make(self) -> np.ndarray:
        if self._still is not None:
            return self._still
        if self._video is not None:
            import cv2

            ok, frame = self._video.read()
            if not ok:  # loop the video
                self._video.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, frame = self._video.read()
            if not ok:
                raise RuntimeError(f"fake camera {self.cam.name}: cannot read {self.fake.file}")
            if frame.shape[:2] != (self.cam.height, self.cam.width):
                frame = cv2.resize(frame, (self.cam.width, self.cam.height))
            return frame
        if self._base is None:  # red: which camera (bright enough not to count as black); green marker
            base = np.zeros((self.cam.height, self.cam.width, 3), np.uint8)
            base[..., 2] = 128 + (self.index * 37) % 128
            base[: self.cam.height // 4, : self.cam.width // 4, 1] = 255  # top-left quarter
            self._base = base
        img = self._frame
        np.copyto(img, self._base)
        img[..., 0] = self.n & 0xFF  # blue: frame number
        return img

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
