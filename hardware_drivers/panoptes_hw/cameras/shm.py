"""The latest frame of every camera in one shared-memory block: a double buffer per camera, each
buffer guarded by a seqlock, so a reader never returns a torn frame.

Per camera (a "slot"): a header written by its capture process (newest sequence number, heartbeat,
pid, counters) and two image buffers, each with (lock, seq, timestamp, flags). The writer fills the
buffer the reader is *not* looking at (frame n goes to buffer n % 2):

    lock += 1 (odd)  ->  image, seq, timestamp, flags  ->  lock += 1 (even)  ->  latest = n

A reader takes ``latest``, copies that buffer and accepts the copy only if the buffer's lock was
even and unchanged across the copy; otherwise (the writer lapped it, two frames within one copy)
it tries again. Every field is an aligned 8-byte word, so each load and store is atomic, and x86's
total store order keeps the writer's stores in program order; on a weakly ordered CPU (ARM) this
scheme would need explicit fences, which Python does not offer.
"""

from __future__ import annotations

import mmap
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

SLOT_HEADER = np.dtype(
    [
        ("latest", "<i8"),  # seq of the newest complete frame, -1 before the first
        ("heartbeat", "<f8"),  # monotonic time of the capture loop's last pass
        ("pid", "<i8"),
        ("status", "<i8"),  # CaptureStatus
        ("frames", "<i8"),  # frames published in this slot (across restarts)
        ("read_failures", "<i8"),
        ("black_frames", "<i8"),
        ("last_read_ok", "<i8"),
        ("last_attempt", "<f8"),  # time of the last read attempt, good or bad
        ("interval_ewma", "<f8"),  # seconds between published frames, smoothed
        ("stop", "<i8"),  # set by the rig: the capture process exits
    ]
)
BUFFER_HEADER = np.dtype([("lock", "<i8"), ("seq", "<i8"), ("timestamp", "<f8"), ("flags", "<i8")])
FLAG_BLACK = 1  # nearly black (counted in the statistics)
FLAG_DARK = 2  # below the camera's min_mean_intensity: the frame is invalid

_ALIGN = 64


def _align(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


@dataclass(frozen=True)
class SlotLayout:
    header: int
    buffers: tuple[int, int]  # offsets of the two buffer headers
    images: tuple[int, int]
    shape: tuple[int, int, int]


def layout(shapes: Sequence[tuple[int, int, int]]) -> tuple[list[SlotLayout], int]:
    """Offsets of every slot; parent and capture processes compute the same from the same shapes."""
    slots, off = [], 0
    for shape in shapes:
        header = off
        off = _align(off + SLOT_HEADER.itemsize)
        buffers = (off, _align(off + BUFFER_HEADER.itemsize))
        off = _align(buffers[1] + BUFFER_HEADER.itemsize)
        nbytes = int(np.prod(shape))
        images = (off, _align(off + nbytes))
        off = _align(images[1] + nbytes)
        slots.append(SlotLayout(header, buffers, images, tuple(int(s) for s in shape)))
    return slots, max(off, _ALIGN)


@dataclass(frozen=True, slots=True)
class SlotFrame:
    image: np.ndarray
    seq: int
    timestamp: float
    flags: int


class Slot:
    """Views of one camera's part of the block."""

    def __init__(self, buf, lay: SlotLayout) -> None:
        self.header = np.ndarray((1,), SLOT_HEADER, buffer=buf, offset=lay.header)
        self.buffers = [np.ndarray((1,), BUFFER_HEADER, buffer=buf, offset=o) for o in lay.buffers]
        self.images = [np.ndarray(lay.shape, np.uint8, buffer=buf, offset=o) for o in lay.images]
        self.shape = lay.shape
        self._last_read = -1  # this reader's newest returned seq

    def get(self, field: str) -> float:
        return self.header[field][0]

    def set(self, field: str, value) -> None:
        self.header[field][0] = value

    def reset(self) -> None:
        self.header[0] = 0
        self.set("latest", -1)
        for b in self.buffers:
            b[0] = 0
            b["seq"][0] = -1

    # ---- writer side (the capture process) ---------------------------------------------------
    def publish(self, image: np.ndarray, timestamp: float, flags: int = 0) -> int:
        """Copy ``image`` (any strides) into the idle buffer and publish it."""
        return self.publish_with(lambda buf: np.copyto(buf, image), timestamp, flags)

    def publish_with(self, fill: Callable[[np.ndarray], None], timestamp: float, flags: int = 0) -> int:
        """``fill(buffer)`` writes the frame straight into the idle buffer (e.g. OpenCV's colour
        conversion with ``dst=``), then the frame is published."""
        n = int(self.get("frames"))
        b = n % 2
        hdr = self.buffers[b]
        lock = int(hdr["lock"][0])
        lock += 1 if lock % 2 == 0 else 2  # odd: being written (a writer killed mid-copy left it odd)
        hdr["lock"][0] = lock
        fill(self.images[b])
        hdr["seq"][0] = n
        hdr["timestamp"][0] = timestamp
        hdr["flags"][0] = flags
        hdr["lock"][0] = lock + 1  # even: complete
        self.set("latest", n)
        self.set("frames", n + 1)
        return n

    # ---- reader side ---------------------------------------------------------------------------
    def read(self, out: np.ndarray | None = None, attempts: int = 8) -> SlotFrame | None:
        """The newest complete frame (copied), None before the first one. Raises ``TornRead`` when
        the writer lapped the reader ``attempts`` times in a row (it cannot, at camera rates)."""
        for _ in range(attempts):
            n = int(self.get("latest"))
            if n < 0:
                return None
            hdr = self.buffers[n % 2]
            before = int(hdr["lock"][0])
            if before % 2:
                continue
            image = np.empty(self.shape, np.uint8) if out is None else out
            np.copyto(image, self.images[n % 2])
            seq, timestamp, flags = int(hdr["seq"][0]), float(hdr["timestamp"][0]), int(hdr["flags"][0])
            # A newer frame than `latest` may already sit in the buffer; returning it is fine, but the next
            # read must then not go back to `latest`: never hand out an older frame than the last one.
            # (A drop of more than 2 is a restarted capture process counting afresh, not this race.)
            if int(hdr["lock"][0]) == before and not (self._last_read - 2 <= seq < self._last_read):
                self._last_read = seq
                return SlotFrame(image, seq, timestamp, flags)
        raise TornRead(f"the frame kept changing under {attempts} reads")


class TornRead(RuntimeError):
    pass


class FrameStore:
    """The shared-memory block. The rig creates it (``create``); capture processes map it by name
    (``attach``), without Python's resource tracker, which would otherwise unlink it when a
    capture process exits."""

    def __init__(self, shapes: Sequence[tuple[int, int, int]], name: str | None = None) -> None:
        self.shapes = [tuple(int(x) for x in s) for s in shapes]
        self._layout, self.nbytes = layout(self.shapes)
        self._owner: shared_memory.SharedMemory | None = None
        self._mmap: mmap.mmap | None = None
        if name is None:
            self._owner = shared_memory.SharedMemory(create=True, size=self.nbytes)
            self.name = self._owner.name
            buf = self._owner.buf
        else:
            self.name = name
            fd = os.open(f"/dev/shm/{name.lstrip('/')}", os.O_RDWR)
            try:
                self._mmap = mmap.mmap(fd, self.nbytes)
            finally:
                os.close(fd)
            buf = self._mmap
        self.slots = [Slot(buf, lay) for lay in self._layout]
        if name is None:
            for s in self.slots:
                s.reset()

    @classmethod
    def attach(cls, name: str, shapes: Sequence[tuple[int, int, int]]) -> FrameStore:
        return cls(shapes, name=name)

    def close(self) -> None:
        """Drop the views and unmap; the creator also unlinks the block."""
        self.slots = []
        try:
            if self._mmap is not None:
                self._mmap.close()
            if self._owner is not None:
                self._owner.close()
        except BufferError:
            pass  # a view is still alive somewhere; the mapping goes with the process
        self._mmap = None
        if self._owner is not None:
            self._owner.unlink()
            self._owner = None
