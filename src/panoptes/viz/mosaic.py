"""One picture per time step of an episode: every camera where it sits on the body, the masks, the
joints, the time and the score.

``MosaicRenderer(robot).render(frame)`` turns a ``MosaicFrame`` (what one observation step held) into an
RGB image laid out by ``viz.layout``. The renderer keeps a short history of the joints for the strip
along the bottom (target against measured, one small plot per joint), so feed it the frames of one
episode in order; ``reset()`` starts the next. Static parts (labels, frames) are drawn once.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from panoptes.robot.description import RobotDescription
from panoptes.viz.layout import MosaicLayout, mosaic_layout

BACKGROUND = (24, 24, 28)
LABEL = (200, 200, 205)
MASKED = (200, 40, 40)
TARGET = (255, 170, 40)  # joint target (the action): orange
MEASURED = (80, 200, 255)  # measured joint: light blue
FONT_SCALE = 0.33


@dataclass(frozen=True, kw_only=True)
class MosaicFrame:
    """What one observation step held. ``images`` (N, H, W, 3) RGB uint8 follows ``cameras``; a camera
    of the robot that is not among them is drawn as "not observed". ``masked`` (N,) marks the cameras
    the runtime dropped (invalid, stale, late) or the recording flagged invalid."""

    time: float  # seconds since the episode started
    cameras: Sequence[str]
    images: np.ndarray
    masked: np.ndarray
    joints: np.ndarray  # (J,) measured, model radians
    target: np.ndarray | None = None  # (J,) commanded (the action), model radians
    top_down: np.ndarray | None = None  # the external view, when it is not among ``cameras``
    score: float | None = None  # the running task score, when known
    title: str = ""

    def __post_init__(self) -> None:
        n = len(self.cameras)
        if len(self.images) != n or len(self.masked) != n:
            raise ValueError(
                f"{n} camera names but {len(self.images)} images and {len(self.masked)} mask flags: they must match"
            )


def _cv2():
    import cv2

    return cv2


class MosaicRenderer:
    def __init__(
        self,
        robot: RobotDescription,
        *,
        tile: int = 64,
        panel: int | None = None,
        strip_seconds: float = 10.0,
        duration_s: float | None = None,
    ) -> None:
        self.robot = robot
        self.layout: MosaicLayout = mosaic_layout(robot, tile=tile, panel=panel)
        self.strip_seconds = strip_seconds
        self.duration_s = duration_s
        self._limits = robot.joint_limits
        self._history: deque[tuple[float, np.ndarray, np.ndarray | None]] = deque()
        self._tiles = {t.camera: t for t in self.layout.tiles}
        self._background = self._draw_background()

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of every rendered picture."""
        return self.layout.width, self.layout.height

    def reset(self) -> None:
        self._history.clear()

    # ---- drawing -----------------------------------------------------------------------------------
    def _draw_background(self) -> np.ndarray:
        cv2 = _cv2()
        L = self.layout
        img = np.full((L.height, L.width, 3), BACKGROUND, np.uint8)
        for t in L.tiles:
            cv2.putText(img, t.label, (t.x + 1, t.y - 3), cv2.FONT_HERSHEY_SIMPLEX, FONT_SCALE, LABEL, 1, cv2.LINE_AA)
            _not_observed(img, t.x, t.y, t.size)
        x, y, w, h = L.strip
        n = self.robot.n_joints
        pw = w // n
        for j, name in enumerate(self.robot.joint_names):
            px = x + j * pw
            cv2.rectangle(img, (px + 1, y), (px + pw - 2, y + h - 1), (60, 60, 66), 1)
            cv2.line(img, (px + 1, y + h // 2), (px + pw - 2, y + h // 2), (45, 45, 50), 1)
            cv2.putText(img, name, (px + 4, y + 11), cv2.FONT_HERSHEY_SIMPLEX, FONT_SCALE, LABEL, 1, cv2.LINE_AA)
        legend_y = y - 3
        cv2.putText(
            img, "target", (x + w - 110, legend_y), cv2.FONT_HERSHEY_SIMPLEX, FONT_SCALE, TARGET, 1, cv2.LINE_AA
        )
        cv2.putText(
            img, "measured", (x + w - 60, legend_y), cv2.FONT_HERSHEY_SIMPLEX, FONT_SCALE, MEASURED, 1, cv2.LINE_AA
        )
        return img

    def render(self, frame: MosaicFrame) -> np.ndarray:
        """-> (height, width, 3) RGB uint8."""
        img = self._background.copy()
        masked = np.asarray(frame.masked, bool)
        for k, name in enumerate(frame.cameras):
            t = self._tiles.get(name)
            if t is None:
                continue  # a camera the robot's mosaic has no place for (another robot's): not drawn
            img[t.y : t.y + t.size, t.x : t.x + t.size] = _fit(frame.images[k], t.size)
            if masked[k]:
                _mark_masked(img, t.x, t.y, t.size)
        if frame.top_down is not None:
            ext = [c.name for c in self.robot.external_cameras if c.name not in frame.cameras]
            if ext:
                t = self._tiles[ext[0]]
                img[t.y : t.y + t.size, t.x : t.x + t.size] = _fit(frame.top_down, t.size)
        self._history.append((frame.time, np.asarray(frame.joints, float), _opt(frame.target)))
        while self._history and self._history[0][0] < frame.time - self.strip_seconds:
            self._history.popleft()
        self._draw_strip(img)
        self._draw_header(img, frame, int(masked.sum()), len(frame.cameras))
        return img

    def _draw_header(self, img: np.ndarray, frame: MosaicFrame, n_masked: int, n_cams: int) -> None:
        cv2 = _cv2()
        clock = f"t {frame.time:5.1f} s" + (f" / {self.duration_s:.0f} s" if self.duration_s else "")
        parts = [frame.title, clock]
        if frame.score is not None:
            parts.append(f"score {frame.score:.2f}")
        parts.append(f"masked {n_masked}/{n_cams}")
        text = "   ".join(p for p in parts if p)
        cv2.putText(img, text, (6, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (240, 240, 240), 1, cv2.LINE_AA)

    def _draw_strip(self, img: np.ndarray) -> None:
        cv2 = _cv2()
        if len(self._history) < 2:
            return
        x, y, w, h = self.layout.strip
        n = self.robot.n_joints
        pw = w // n
        times = np.array([t for t, _, _ in self._history])
        t_end = times[-1]
        u = 1.0 - (t_end - times) / self.strip_seconds  # 0 (oldest shown) .. 1 (now)
        joints = np.stack([q for _, q, _ in self._history])  # (T, J)
        has_target = all(a is not None for _, _, a in self._history)
        targets = np.stack([a for _, _, a in self._history]) if has_target else None
        lo, hi = self._limits[:, 0], self._limits[:, 1]
        top, span = y + 14, h - 18
        for j in range(n):
            px = x + j * pw + 3
            xs = px + u * (pw - 8)
            for series, colour in ((targets, TARGET), (joints, MEASURED)):
                if series is None:
                    continue
                v = np.clip((series[:, j] - lo[j]) / (hi[j] - lo[j]), 0.0, 1.0)
                ys = top + (1.0 - v) * span
                pts = np.stack([xs, ys], axis=1).round().astype(np.int32)[None]
                cv2.polylines(img, pts, False, colour, 1, cv2.LINE_AA)


def _opt(a) -> np.ndarray | None:
    return None if a is None else np.asarray(a, float)


def _fit(image: np.ndarray, size: int) -> np.ndarray:
    """Square centre crop, then resize to ``size``."""
    h, w = image.shape[:2]
    s = min(h, w)
    image = image[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
    if s == size:
        return image
    cv2 = _cv2()
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if s > size else cv2.INTER_LINEAR)


def _not_observed(img: np.ndarray, x: int, y: int, size: int) -> None:
    cv2 = _cv2()
    img[y : y + size, x : x + size] = (40, 40, 46)
    cv2.putText(img, "not observed", (x + 4, y + size // 2 + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (110, 110, 120), 1,
                cv2.LINE_AA)  # fmt: skip


def _mark_masked(img: np.ndarray, x: int, y: int, size: int) -> None:
    """Darken the tile, cross it out and frame it in red: the policy did not get this image."""
    cv2 = _cv2()
    region = img[y : y + size, x : x + size]
    region //= 3
    cv2.line(img, (x, y), (x + size - 1, y + size - 1), MASKED, 1, cv2.LINE_AA)
    cv2.line(img, (x + size - 1, y), (x, y + size - 1), MASKED, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x, y), (x + size - 1, y + size - 1), MASKED, 2)
    cv2.putText(img, "MASKED", (x + 4, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 90, 90), 1, cv2.LINE_AA)
