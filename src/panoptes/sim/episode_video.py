"""The mosaic video of one simulated evaluation episode (``panoptes sim eval``).

What the policy saw, step by step: the observation assembler's newest step (its images and which
cameras it masked), the target the runner sent and the joints it measured, the top-down view (rendered
for people, at the panel's size, by a renderer of its own) and the task's running score.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from panoptes.data.schema import StepRecord
from panoptes.runtime.observer import ObservationStep
from panoptes.sim.env import SimRobot
from panoptes.viz.episode import EpisodeVideo
from panoptes.viz.mosaic import MosaicFrame, MosaicRenderer

TILE = 64


class TopDownView:
    """The external camera rendered for people, at its own size, by a renderer kept for a whole
    evaluation (making a GL context costs more than a second on a CPU)."""

    def __init__(self, env: SimRobot, side: int) -> None:
        from panoptes.sim.render import MultiCameraRenderer

        external = [c.name for c in env.robot.external_cameras]
        if not external:
            raise ValueError(f"robot {env.robot.name!r} has no external camera to show from above")
        self.camera = external[0]
        self.env = env
        self.seconds = 0.0
        # Without multisampling: on Mesa's CPU driver 4x MSAA (the scene's offsamples) about doubles the
        # cost of this view, and the mosaic scales it up anyway. Only this renderer's context is affected:
        # offsamples is read when a context is made.
        quality = env.model.vis.quality
        samples, quality.offsamples = quality.offsamples, 0
        try:
            self._renderer = MultiCameraRenderer(env.model, [self.camera], side, side)
        finally:
            quality.offsamples = samples

    def render(self) -> np.ndarray:
        start = time.perf_counter()
        image = self._renderer.render(self.env.data)[0]
        self.seconds += time.perf_counter() - start
        return image

    def close(self) -> None:
        self._renderer.close()


def top_down_view(env: SimRobot, tile: int = TILE, scale: float = 0.5) -> TopDownView | None:
    """A view for ``SimEpisodeVideo``, rendered at ``scale`` of the mosaic panel and scaled up there: on
    Mesa's CPU driver a render costs about 0.3 us per pixel, so a full-size view every step would cost
    more than the episode's own cameras."""
    if not env.robot.external_cameras:
        return None
    side = MosaicRenderer(env.robot, tile=tile).layout.tile(env.robot.external_cameras[0].name).size
    return TopDownView(env, max(32, int(side * scale)))


class SimEpisodeVideo:
    def __init__(
        self,
        env: SimRobot,
        path: str | Path,
        view: TopDownView | None = None,
        *,
        title: str = "",
        tile: int = TILE,
        hold: bool = False,
    ) -> None:
        self.env = env
        self.title = title
        self.video = EpisodeVideo(
            path, env.robot, fps=env.config.obs_hz, duration_s=env.task.episode_seconds, tile=tile, hold=hold
        )
        self.view = view
        self._last_time: float | None = None
        self._view_s0 = view.seconds if view is not None else 0.0

    def _view(self, cameras: Sequence[str]) -> np.ndarray | None:
        if self.view is None or self.view.camera in cameras:
            return None  # the policy observes it: the mosaic shows what it got
        return self.view.render()

    def observe(self, step: ObservationStep, cameras: Sequence[str], score: float) -> None:
        """Add the assembler's newest step once (call it every control tick; repeats are ignored)."""
        if step.time == self._last_time:
            return
        self._last_time = step.time
        self.video.add(
            MosaicFrame(
                time=step.time, cameras=list(cameras), images=step.images,
                masked=step.masked, joints=step.joints,
                target=self.env.target, top_down=self._view(cameras), score=score, title=self.title,
            )
        )  # fmt: skip

    def record(self, record: StepRecord, score: float) -> None:
        """Add one expert step (its recorded frames, if it rendered any, and its action)."""
        frames = record.frames
        images = np.stack([f.image for f in frames]) if frames else np.zeros((0, 1, 1, 3), np.uint8)
        self.video.add(
            MosaicFrame(
                time=record.timestamp, cameras=[f.camera for f in frames], images=images,
                masked=np.array([not f.valid for f in frames], bool), joints=record.joints, target=record.action,
                top_down=self._view([f.camera for f in frames]), score=score, title=self.title,
            )
        )  # fmt: skip

    def close(self) -> Path:
        return self.video.close()

    @property
    def seconds(self) -> float:
        """Drawing and encoding (on the video's thread) plus this episode's top-down renders."""
        view_s = self.view.seconds - self._view_s0 if self.view is not None else 0.0
        return self.video.seconds + view_s
