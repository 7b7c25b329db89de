"""The shared-memory double buffer with seqlocks never hands out a torn frame, even against a
writer that publishes as fast as it can."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

from panoptes_hw.cameras.shm import FrameStore

SHAPE = (240, 320, 3)


def _hammer(name: str, seconds: float) -> None:
    store = FrameStore.attach(name, [SHAPE])
    slot = store.slots[0]
    frame = np.empty(SHAPE, np.uint8)
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        frame.fill(n & 0xFF)  # every byte of frame n is n mod 256
        slot.publish(frame, time.monotonic())
        n += 1
    store.close()


def test_reader_never_sees_a_torn_frame():
    store = FrameStore([SHAPE])
    slot = store.slots[0]
    assert slot.read() is None  # nothing published yet
    writer = mp.get_context("fork").Process(target=_hammer, args=(store.name, 1.0))
    writer.start()
    seen, out = [], np.empty(SHAPE, np.uint8)
    try:
        while writer.is_alive():
            got = slot.read(out=out, attempts=64)
            if got is None:
                continue
            first = got.image.flat[0]
            assert (got.image == first).all(), f"torn frame at seq {got.seq}"
            assert first == got.seq & 0xFF  # image and its header belong together
            seen.append(got.seq)
    finally:
        writer.join()
        store.close()
    assert len(seen) > 50 and np.all(np.diff(seen) >= 0) and seen[-1] > seen[0] + 100


def test_a_writer_killed_mid_copy_does_not_poison_the_buffer():
    store = FrameStore([(4, 4, 3)])
    slot = store.slots[0]
    slot.publish(np.full((4, 4, 3), 1, np.uint8), 1.0)
    slot.buffers[1]["lock"][0] += 1  # frame 1's writer died with the lock odd
    slot.publish(np.full((4, 4, 3), 2, np.uint8), 2.0)  # its successor writes that buffer
    got = slot.read()
    assert got.seq == 1 and (got.image == 2).all()
    assert int(slot.buffers[1]["lock"][0]) % 2 == 0
    store.close()
