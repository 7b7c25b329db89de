"""H.264 mp4 files through PyAV (FFmpeg's libx264 encoder, bundled in PyAV's wheels).

OpenCV's bundled FFmpeg on this platform has no software H.264 encoder (only ``h264_v4l2m2m``, which
needs a hardware device), and ``mp4v`` files do not play in browsers; libx264 with yuv420p does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def import_av():
    try:
        import av
    except ImportError as e:
        raise ImportError(
            "writing episode videos needs PyAV (FFmpeg with libx264): pip install av "
            "(a dependency of panoptes: reinstall with `make install`)"
        ) from e
    return av


class VideoWriter:
    """``with VideoWriter(path, fps) as v: v.write(rgb)``; every frame has the first frame's size
    (even width and height). Frames are encoded as they arrive: nothing is held in memory."""

    def __init__(self, path: str | Path, fps: float, *, crf: int = 26, preset: str = "ultrafast") -> None:
        self.path = Path(path)
        self.fps = fps
        self.crf = crf
        self.preset = preset
        self.frames = 0
        self._container = None
        self._stream = None
        self._size: tuple[int, int] | None = None

    def _open(self, width: int, height: int) -> None:
        from fractions import Fraction

        av = import_av()
        if width % 2 or height % 2:
            raise ValueError(f"H.264 (yuv420p) needs even frame sides, got {width}x{height}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # +faststart: the index goes first, so a browser starts playing before the whole file has arrived
        container = av.open(str(self.path), mode="w", container_options={"movflags": "+faststart"})
        stream = container.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        # one encoder thread: the rollout and the renderer already use the cores
        stream.options = {"crf": str(self.crf), "preset": self.preset, "threads": "1"}
        self._container, self._stream = container, stream
        self._size = (width, height)

    def write(self, rgb: np.ndarray) -> None:
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"frames must be RGB uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
        h, w = rgb.shape[:2]
        if self._container is None:
            self._open(w, h)
        elif (w, h) != self._size:
            raise ValueError(f"frame {self.frames} is {w}x{h}; this video is {self._size[0]}x{self._size[1]}")
        av = import_av()
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None or self._stream is None:
            return
        for packet in self._stream.encode():  # flush the encoder's delayed frames
            self._container.mux(packet)
        self._container.close()
        self._container = self._stream = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_video(path: str | Path) -> tuple[list[np.ndarray], dict]:
    """Decode every frame (RGB uint8) and the stream's facts: codec, fps, width, height."""
    av = import_av()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {
            "codec": stream.codec_context.name,
            "fps": float(stream.average_rate) if stream.average_rate else None,
            "width": stream.codec_context.width,
            "height": stream.codec_context.height,
        }
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    return frames, info
