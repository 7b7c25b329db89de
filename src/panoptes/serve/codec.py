"""Observations to and from the wire: JPEG frames, packed joints, and the server's checks.

The client encodes each camera's frame once: a step it sent before (the older step of a window is
the newer step of the previous one) reuses its JPEG bytes. The server decodes and checks everything
against its policy's spec before the policy sees it; whatever does not fit raises ``ObservationRefused``
with a one-line reason, which the server sends back as the call's status.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoptes.errors import UserError
from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS

MAX_SIDE = 4096  # a frame's height or width
JPEG_SOI = b"\xff\xd8"


class ObservationRefused(UserError, ValueError):
    """A request the server will not hand its policy: wrong cameras, shapes, dtypes or values."""


@dataclass(kw_only=True)
class EncodeStats:
    frames_encoded: int = 0
    frames_reused: int = 0
    encode_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))  # per observation


class FrameEncoder:
    """RGB uint8 frames -> JPEG bytes, remembering each camera's last few frames so a step sent
    before is not encoded again (bitwise equality of the pixels, as the server's feature cache)."""

    def __init__(self, n_cameras: int, quality: int = 90, keep: int = 3) -> None:
        if not 1 <= quality <= 100:
            raise ValueError(f"JPEG quality must be in [1, 100], got {quality}")
        self.quality = quality
        self._recent: list[deque[tuple[np.ndarray, bytes]]] = [deque(maxlen=keep) for _ in range(n_cameras)]
        self.stats = EncodeStats()

    def encode(self, camera: int, image: np.ndarray) -> bytes:
        for seen, data in self._recent[camera]:
            if seen.shape == image.shape and np.array_equal(seen, image):
                self.stats.frames_reused += 1
                return data
        data = encode_jpeg(image, self.quality)
        self._recent[camera].append((image.copy(), data))
        self.stats.frames_encoded += 1
        return data


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"could not JPEG-encode a frame of shape {image.shape}")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> RGB uint8 (H, W, 3); a grayscale, 16-bit or non-JPEG frame raises."""
    import cv2

    if not data.startswith(JPEG_SOI):
        raise ObservationRefused("a frame is not JPEG data (it does not start with the JPEG marker FF D8)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ObservationRefused(f"a frame of {len(data)} bytes could not be decoded as JPEG")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ObservationRefused(f"frames must be 8-bit 3-channel colour JPEG, got {image.dtype} {image.shape}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def fill_observation(message: Any, obs: dict[str, Any], camera_names: Sequence[str], encoder: FrameEncoder) -> None:
    """A runner observation (B = 1: ``images`` (1, S, N, H, W, 3) uint8, ``camera_valid`` (1, S, N),
    ``joints`` (1, S, J)) into an ``Observation`` message."""
    start = time.perf_counter()
    images = _numpy(obs[IMAGES])
    valid = _numpy(obs[CAMERA_VALID])
    joints = _numpy(obs[JOINTS])
    if images.ndim != 6 or images.shape[0] != 1 or images.dtype != np.uint8:
        raise ValueError(f"a remote policy takes one observation of uint8 images (1, S, N, H, W, 3), got "
                         f"{images.dtype} {images.shape}")  # fmt: skip
    _, steps, n, h, w, _ = images.shape
    message.steps, message.height, message.width = steps, h, w
    message.camera_names.extend(camera_names)
    message.jpeg.extend(encoder.encode(c, images[0, s, c]) for s in range(steps) for c in range(n))
    message.camera_valid.extend(bool(v) for v in valid.reshape(-1))
    message.joints.extend(np.asarray(joints, dtype=np.float32).reshape(-1).tolist())
    encoder.stats.encode_s.append(time.perf_counter() - start)


@dataclass(frozen=True, kw_only=True)
class Expected:
    """What the served policy takes: the checks a request must pass."""

    camera_names: tuple[str, ...]
    n_joints: int
    T_o: int


def read_observation(message: Any, expected: Expected, *, steps: Sequence[int]) -> dict[str, np.ndarray]:
    """An ``Observation`` message -> the policy's observation (numpy, B = 1); ``steps`` are the step
    counts this call accepts. Anything else raises ``ObservationRefused`` with a one-line reason."""
    S, names = message.steps, tuple(message.camera_names)
    if S not in steps:
        raise ObservationRefused(f"steps={S}: this call takes {' or '.join(map(str, steps))} observation steps")
    if names != expected.camera_names:
        raise ObservationRefused(
            f"cameras {list(names)}: the policy takes {list(expected.camera_names)}, in that order"
        )
    N, J = len(names), expected.n_joints
    h, w = message.height, message.width
    if not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE):
        raise ObservationRefused(f"frame size {h}x{w}: height and width must be in 1..{MAX_SIDE}")
    counts = (  # (the message's field, values it holds, values expected, per step of what)
        ("jpeg", len(message.jpeg), S * N, f"{N} cameras"),
        ("camera_valid", len(message.camera_valid), S * N, f"{N} cameras"),  # not a key: a field of the message
        ("joints", len(message.joints), S * J, f"{J} joints"),  # not a key: a field of the message
    )
    for what, got, want, per_step in counts:
        if got != want:
            raise ObservationRefused(f"{what} has {got} values, expected {want} ({S} steps x {per_step})")
    joints = np.asarray(message.joints, dtype=np.float32).reshape(1, S, J)
    if not np.isfinite(joints).all():
        raise ObservationRefused("joints hold NaN or infinite values")
    images = np.empty((1, S, N, h, w, 3), np.uint8)
    for i, data in enumerate(message.jpeg):
        frame = decode_jpeg(data)
        if frame.shape[:2] != (h, w):
            raise ObservationRefused(f"frame {i} ({names[i % N]}) is {frame.shape[0]}x{frame.shape[1]}, "
                                     f"the request says {h}x{w}")  # fmt: skip
        images[0, i // N, i % N] = frame
    valid = np.asarray(message.camera_valid, dtype=bool).reshape(1, S, N)
    return {IMAGES: images, CAMERA_VALID: valid, JOINTS: joints}


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)
