"""The twin's renderer in a process of its own. Rendering 22 cameras holds the interpreter lock
for long stretches (the GL read-back); in the twin's process it would starve the emulated servos
past dynamixel-sdk's packet timeout. This process builds the same scene (same task, same seed:
``reset`` also sets the per-episode colours and furniture), takes the simulation's ``qpos`` from a
small shared block on each frame request, renders every camera and publishes the frames
(``TwinCameraPublisher``)."""

from __future__ import annotations

import time
from multiprocessing import shared_memory

import numpy as np

# the request block, float64: [stop, request counter, seed, timestamp, qpos...]
STOP, REQUEST, SEED, STAMP, QPOS = 0, 1, 2, 3, 4


def render_main(task: str, overrides: dict, sim: dict, cameras: list[str], block: str, meta: str, owner: int) -> None:
    import os

    # Mesa's llvmpipe starts a rasteriser thread per core; at 96x96 they add CPU without speed, and
    # on a loaded 2-core machine they compete with the rollout they feed (22 cameras, measured with
    # the twin running beside: 104 ms of CPU per frame set with the default, 78 ms with one thread).
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task
    from panoptes_hw.cameras.capture import process_alive
    from panoptes_hw.twin.cameras import TwinCameraPublisher

    shm = shared_memory.SharedMemory(name=block)
    try:
        env = SimRobot(get_task(task, **overrides), SimConfig(cameras=tuple(cameras), **sim))
        nq = env.model.nq
        state = np.ndarray((QPOS + nq,), np.float64, buffer=shm.buf)
        publisher = TwinCameraPublisher(meta, cameras, (env.config.height, env.config.width, 3))
        mj = env._mj
        seed, done, next_check = None, 0.0, 0.0
        try:
            while not state[STOP]:
                if time.monotonic() > next_check:  # the twin died without a word: so does this process
                    if not process_alive(owner):
                        break
                    next_check = time.monotonic() + 0.5
                if state[REQUEST] == done:
                    time.sleep(0.001)
                    continue
                done = float(state[REQUEST])
                if int(state[SEED]) != seed:
                    seed = int(state[SEED])
                    env.reset(seed)
                env.data.qpos[:] = state[QPOS : QPOS + nq]
                mj.mj_forward(env.model, env.data)
                publisher.publish(env.render(), time.monotonic())
        finally:
            publisher.close()
            env.close()
    finally:
        del state
        shm.close()
