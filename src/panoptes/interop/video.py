"""MP4 video through PyAV (FFmpeg): one writer per camera, and a reader that walks frames in order.

Frames carry integer presentation times in units of 1/fps, so frame k of a file is at k / fps seconds,
what LeRobotDataset's ``from_timestamp + timestamp`` lookup expects.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from panoptes.errors import MissingFileError
from panoptes.interop.codecs import import_av

CODECS = {"h264": ("libx264", 18), "av1": ("libsvtav1", 30)}  # name -> (encoder, default crf)


class VideoWriter:
    def __init__(
        self,
        path: str | os.PathLike,
        fps: int,
        width: int,
        height: int,
        codec: str = "h264",
        crf: int | None = None,
        gop: int = 2,
    ) -> None:
        av = import_av("writing videos")
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
        if width % 2 or height % 2:
            raise ValueError(f"yuv420p video needs even sizes, got {width}x{height}; resize the images first")
        encoder, default_crf = CODECS[codec]
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.path), mode="w", options={"movflags": "faststart"})
        self._stream = self._container.add_stream(encoder, rate=fps)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._time_base = Fraction(1, fps)  # the muxer changes the stream's own time base once it starts
        self._stream.time_base = self._time_base
        # A short GOP keeps seeking to an episode's first frame cheap (LeRobot's default is 2).
        options = {"crf": str(crf if crf is not None else default_crf), "g": str(gop)}
        if codec == "h264":
            options["preset"] = "medium"
        else:
            options["preset"] = "12"
        self._stream.options = options
        self.codec, self.fps, self.width, self.height = codec, fps, width, height
        self.n_frames = 0
        self._av = av

    def add(self, rgb: np.ndarray) -> None:
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(
                f"{self.path}: frames must be uint8 ({self.height}, {self.width}, 3), got {rgb.dtype} {rgb.shape}"
            )
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.n_frames
        frame.time_base = self._time_base
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.n_frames += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


class VideoReader:
    """Sequential reader: ``read(from_s, n)`` returns n RGB frames from time ``from_s`` on, seeking only
    when the request is not where the last one ended."""

    def __init__(self, path: str | os.PathLike) -> None:
        av = import_av("reading videos")
        self.path = Path(path)
        if not self.path.exists():
            raise MissingFileError(f"video {self.path} does not exist")
        self._container = av.open(str(self.path))
        self._stream = self._container.streams.video[0]
        self._frames = None
        self._next_t: float | None = None
        self.tolerance = 1e-4

    def _iter(self):
        for frame in self._container.decode(self._stream):
            yield float(frame.pts * frame.time_base), frame

    def read(self, from_s: float, n: int) -> np.ndarray:
        if self._frames is None or self._next_t is None or abs(self._next_t - from_s) > self.tolerance:
            offset = int(max(0.0, from_s) / self._stream.time_base)
            self._container.seek(offset, stream=self._stream, backward=True, any_frame=False)
            self._frames = self._iter()
        out = []
        last = None
        for t, frame in self._frames:
            if t < from_s - self.tolerance:
                continue
            out.append(frame.to_ndarray(format="rgb24"))
            last = t
            if len(out) == n:
                break
        if len(out) < n:
            raise ValueError(f"{self.path}: expected {n} frames from {from_s:.4f} s, the file has {len(out)}")
        rate = self._stream.average_rate or self._stream.guessed_rate
        self._next_t = last + (1.0 / float(rate) if rate else 0.0)
        return np.stack(out)

    def count(self) -> int:
        self._container.seek(0)
        n = sum(1 for _ in self._container.decode(self._stream))
        self._frames, self._next_t = None, None
        return n

    @property
    def size(self) -> tuple[int, int]:
        return self._stream.codec_context.height, self._stream.codec_context.width

    @property
    def codec_name(self) -> str:
        return self._stream.codec_context.name

    def close(self) -> None:
        self._container.close()
