"""UVC cameras captured in their own processes into shared memory, read as ``Frame`` records."""

from panoptes_hw.cameras.config import (
    CameraConfig,
    CameraRigConfig,
    CameraSourceKind,
    FakeCameraConfig,
    FakePattern,
    StartMethod,
)
from panoptes_hw.cameras.rig import CameraDeviceMissing, CameraRig, CameraStartError, CameraStats, FrameProblem

__all__ = [
    "CameraConfig",
    "CameraDeviceMissing",
    "CameraRig",
    "CameraRigConfig",
    "CameraSourceKind",
    "CameraStartError",
    "CameraStats",
    "FakeCameraConfig",
    "FakePattern",
    "FrameProblem",
    "StartMethod",
]
