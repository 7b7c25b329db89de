"""Camera sources by name (a camera's ``source:``). A source opens one camera inside its capture
process and reads BGR frames from it: ``read() -> (ok, frame or None, capture time)`` and
``close()``. Each entry is a factory ``(camera, slot index, process life) -> source``.

``v4l`` (``capture.py``) and ``fake`` (``fake.py``) live with the cameras; the simulated twin adds
``twin`` (``twin/cameras.py``). The rig looks a camera's factory up in its own process and hands it
to the capture process, which therefore imports only the module of the source it opens.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from panoptes.registry import Registry

if TYPE_CHECKING:
    import numpy as np

    from panoptes_hw.cameras.config import CameraConfig


class CameraSource(Protocol):
    def read(self) -> tuple[bool, np.ndarray | None, float]: ...

    def close(self) -> None: ...


SourceFactory = Callable[["CameraConfig", int, int], CameraSource]

# The modules that register the built-in sources, imported on the first look-up.
camera_sources: Registry[SourceFactory] = Registry(
    "camera_sources",
    "camera source",
    builtins=("panoptes_hw.cameras.capture", "panoptes_hw.cameras.fake", "panoptes_hw.twin.cameras"),
)
