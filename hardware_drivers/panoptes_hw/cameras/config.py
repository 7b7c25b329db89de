"""Camera configuration: one entry per camera, named by the robot's camera names and by a stable
V4L device path (``/dev/v4l/by-path/...`` or ``/dev/v4l/by-id/...``), never ``/dev/videoN``, whose
numbers change from boot to boot."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum


class CameraSourceKind(StrEnum):
    V4L = "v4l"  # a UVC camera through OpenCV's V4L2 backend
    FAKE = "fake"  # generated or file-backed frames, for tests and demos
    TWIN = "twin"  # frames rendered by the simulated twin (device: the twin's cameras.json)


class FakePattern(StrEnum):
    COUNTER = "counter"  # every pixel's blue byte is the frame counter; a marker in the top-left corner
    FILE = "file"  # an image or a video file, looped


class StartMethod(StrEnum):
    FORKSERVER = "forkserver"
    SPAWN = "spawn"
    FORK = "fork"


@dataclass(kw_only=True)
class FakeCameraConfig:
    """A fake camera and the faults it injects. Frame numbers count from 0 in each life of the
    capture process; faults fire only in the first ``fault_lives`` lives, so a restarted process
    recovers (set it higher for a camera that keeps failing)."""

    pattern: FakePattern = FakePattern.COUNTER
    file: str | None = None
    fault_lives: int = 1
    stall_at_frame: int | None = None  # the read blocks for stall_s (a hung V4L read)
    stall_s: float = 1.0
    die_at_frame: int | None = None  # the capture process exits without a word
    black_at_frame: int | None = None  # black_count black frames from here
    black_count: int = 1
    fail_at_frame: int | None = None  # fail_count failed reads from here
    fail_count: int = 1

    def __post_init__(self) -> None:
        self.pattern = FakePattern(self.pattern)
        if self.pattern is FakePattern.FILE and not self.file:
            raise ValueError("fake camera with pattern 'file' needs file: an image or video path")
        if self.stall_s < 0 or self.black_count < 0 or self.fail_count < 0 or self.fault_lives < 0:
            raise ValueError(f"fake camera fault settings must be >= 0, got {self}")


@dataclass(kw_only=True)
class CameraConfig:
    name: str  # the robot's camera name, e.g. head_tip
    device: str = ""  # /dev/v4l/by-path/... or /dev/v4l/by-id/... (V4L cameras)
    source: CameraSourceKind = CameraSourceKind.V4L
    rotate_180: bool = False  # mounted upside down: turned once at capture, never in recorded data
    width: int = 640
    height: int = 480
    fps: float = 30.0
    fourcc: str = "MJPG"  # 21 cameras at 640x480 only fit the USB bus compressed
    crop: tuple[int, int] | None = None  # centre crop (height, width) in captured pixels, e.g. [480, 480]
    resize: tuple[int, int] | None = None  # (height, width) after the crop, e.g. [224, 224]
    min_mean_intensity: float | None = None  # frames darker than this are marked invalid (None: off)
    fake: FakeCameraConfig | None = None

    def __post_init__(self) -> None:
        self.source = CameraSourceKind(self.source)
        if self.crop is not None:
            self.crop = (int(self.crop[0]), int(self.crop[1]))
            if not (0 < self.crop[0] <= self.height and 0 < self.crop[1] <= self.width):
                raise ValueError(f"camera {self.name}: crop {self.crop} must fit in {self.height}x{self.width}")
        if self.resize is not None:
            self.resize = (int(self.resize[0]), int(self.resize[1]))
            if min(self.resize) <= 0:
                raise ValueError(f"camera {self.name}: resize must be positive (height, width), got {self.resize}")
        if self.width <= 0 or self.height <= 0 or not 0 < self.fps <= 240:
            raise ValueError(f"camera {self.name}: need width, height > 0 and fps in (0, 240], got {self}")
        if len(self.fourcc) != 4:
            raise ValueError(f"camera {self.name}: fourcc must be 4 characters, got {self.fourcc!r}")
        if self.source is CameraSourceKind.V4L and not self.device:
            raise ValueError(f"camera {self.name}: device is required, e.g. /dev/v4l/by-path/pci-...-video-index0")
        if self.source is CameraSourceKind.FAKE and self.fake is None:
            self.fake = FakeCameraConfig()
        if self.source is CameraSourceKind.TWIN and not self.device:
            raise ValueError(f"camera {self.name}: a twin camera needs device: the twin's cameras.json")

    @property
    def output_shape(self) -> tuple[int, int, int]:
        """(H, W, 3): what lands in shared memory and in recorded data."""
        if self.resize is not None:
            return (*self.resize, 3)
        if self.crop is not None:
            return (*self.crop, 3)
        return (self.height, self.width, 3)


@dataclass(kw_only=True)
class CameraRigConfig:
    devices: tuple[CameraConfig, ...] = field(default_factory=tuple)
    max_age_s: float = 0.25  # a frame older than this is invalid (latency measured 15-100 ms)
    stall_restart_s: float = 2.0  # a capture process silent this long is killed and restarted
    restart_backoff_s: float = 0.5
    max_consecutive_failures: int = 30  # the capture process reopens the device after this many failed reads
    start_method: StartMethod = StartMethod.FORKSERVER
    ready_timeout_s: float = 15.0

    def __post_init__(self) -> None:
        self.devices = tuple(self.devices)
        self.start_method = StartMethod(self.start_method)
        names = [c.name for c in self.devices]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        devices = [c.device for c in self.devices if c.source is CameraSourceKind.V4L]
        if len(set(devices)) != len(devices):
            raise ValueError(f"two cameras name the same device: {devices}")
        for v in ("max_age_s", "stall_restart_s", "ready_timeout_s"):
            if not getattr(self, v) > 0:
                raise ValueError(f"cameras.{v} must be > 0, got {getattr(self, v)}")

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.devices]
