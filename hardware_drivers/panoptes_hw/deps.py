"""The one place that imports heavy optional modules and says what to install when one is missing."""

from __future__ import annotations

import importlib
from types import ModuleType

_PIP_NAMES = {
    "dynamixel_sdk": "dynamixel-sdk",
    "cv2": "opencv-python-headless",
    "serial": "pyserial",
    "webdataset": "webdataset",
}


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise an ImportError that names the package to install."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        pip_name = _PIP_NAMES.get(module, module)
        raise ImportError(
            f"{purpose} needs the Python module {module!r}, which is not importable ({e}). "
            f"Install it with `pip install {pip_name}` or reinstall panoptes-hw: "
            "`pip install -e hardware_drivers`."
        ) from e
