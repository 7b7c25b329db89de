"""Episode videos: one mosaic per observation step, written as an H.264 mp4.

``EpisodeVideo`` is what a rollout calls (``panoptes sim eval`` here, ``panoptes rollout --record`` on
the robot or the twin): ``video.add(MosaicFrame(...))`` once per observation step, ``video.close()`` at
the end. ``demo_video(root, episode, out)`` does the same for a recorded or imported demonstration.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import numpy as np

from panoptes.errors import DataError
from panoptes.robot.description import RobotDescription
from panoptes.viz.mosaic import MosaicFrame, MosaicRenderer
from panoptes.viz.video import VideoWriter


class EpisodeVideo:
    """Draws and encodes on a thread of its own (OpenCV and FFmpeg release the GIL), so a rollout pays
    only for handing the frame over; ``background=False`` does the work in ``add``. ``seconds`` is the
    drawing and encoding time, wherever it ran."""

    def __init__(
        self,
        path: str | Path,
        robot: RobotDescription,
        *,
        fps: float = 10.0,
        duration_s: float | None = None,
        tile: int = 64,
        panel: int | None = None,
        background: bool = True,
        hold: bool = False,
    ) -> None:
        self.path = Path(path)
        # hold: keep the frames, draw nothing until release() (the caller decides later whether this
        # episode gets a video at all: drop() then writes no file)
        self._held: list[MosaicFrame] | None = [] if hold else None
        self.renderer = MosaicRenderer(robot, tile=tile, panel=panel, duration_s=duration_s)
        self.writer = VideoWriter(self.path, fps)
        self.seconds = 0.0
        self.last: np.ndarray | None = None  # the newest mosaic (a still for the README or a report)
        self._error: BaseException | None = None
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=16)  # bounded: a slow encoder slows the rollout, never fills memory
            self._thread = threading.Thread(target=self._work, name="panoptes-video", daemon=True)
            self._thread.start()

    @property
    def frames(self) -> int:
        return self.writer.frames

    def add(self, frame: MosaicFrame) -> None:
        self._raise()
        if self._held is not None:
            self._held.append(frame)
        elif self._queue is None:
            self._draw(frame)
        else:
            self._queue.put(frame)

    @property
    def held(self) -> bool:
        return self._held is not None

    def release(self) -> None:
        """Draw and encode the held frames (then behave as an ordinary video)."""
        frames, self._held = self._held or [], None
        for frame in frames:
            self.add(frame)

    def drop(self) -> None:
        """Forget the held frames: ``close()`` then writes no file."""
        self._held = []

    def _draw(self, frame: MosaicFrame) -> None:
        start = time.perf_counter()
        self.last = self.renderer.render(frame)
        self.writer.write(self.last)
        self.seconds += time.perf_counter() - start

    def _work(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self._error is None:
                try:
                    self._draw(frame)
                except BaseException as e:  # re-raised on the caller's thread
                    self._error = e

    def _raise(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"writing the episode video {self.path} failed: {self._error}") from self._error

    def close(self) -> Path:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        start = time.perf_counter()
        self.writer.close()
        self.seconds += time.perf_counter() - start
        self._raise()
        return self.path

    def __enter__(self) -> EpisodeVideo:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def demo_frames(root: str | Path, episode: int | str, robot: RobotDescription):
    """Yield (MosaicFrame, episode id, length) for each recorded step of episode ``episode`` (its
    position in the manifest) of the dataset at ``root``: the recorded images and valid flags, the
    follower's joints and the leader's action as the target."""
    from panoptes.data.reader import episode_sources, iter_step_chunks

    sources = episode_sources(root)
    if isinstance(episode, str):  # an episode id (what a recorder hands back)
        ids = [s.episode_id for s in sources]
        if episode not in ids:
            raise DataError(f"{root} has no episode {episode!r}; it holds {ids}")
        episode = ids.index(episode)
    if not 0 <= episode < len(sources):
        raise DataError(
            f"{root} holds {len(sources)} episode(s) (0..{len(sources) - 1}); there is no episode {episode}"
        )
    src = sources[episode]
    cameras = list(src.recorded_cameras)
    t0 = None
    for chunk in iter_step_chunks(src, cameras):
        for i in range(len(chunk)):
            t = float(chunk.timestamp[i])
            t0 = t if t0 is None else t0
            yield (
                MosaicFrame(
                    time=t - t0,
                    cameras=cameras,
                    images=chunk.images[i],
                    masked=~chunk.camera_valid[i],
                    joints=chunk.joints[i],
                    target=chunk.action[i],
                    title=f"{src.episode_id} ({src.split})",
                ),
                src,
            )


def demo_video(
    root: str | Path, episode: int | str, out: str | Path, robot: RobotDescription, fps: float | None = None
) -> EpisodeVideo:
    """Write the mosaic video of one demonstration; returns the closed ``EpisodeVideo``."""
    from panoptes.data.writer import read_manifest

    manifest = read_manifest(root)
    fps = fps or float(manifest.get("obs_hz") or 10.0)
    video = None
    try:
        for frame, src in demo_frames(root, episode, robot):
            if video is None:
                video = EpisodeVideo(out, robot, fps=fps, duration_s=src.length / fps)
            video.add(frame)
    finally:
        if video is not None:
            video.close()
    if video is None:
        raise ValueError(f"episode {episode} of {root} has no steps")
    return video
