"""The one place the simulator imports MuJoCo.

MuJoCo picks its OpenGL backend when it is first imported, from ``MUJOCO_GL``. We default it to EGL
(headless; Mesa's software driver on a CPU-only machine, the vendor driver on a GPU) unless the user
chose one, and we do it when a scene is built, never when ``panoptes`` is imported.
"""

from __future__ import annotations

import os
from types import ModuleType

DEFAULT_GL = "egl"
SYSTEM_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
}


def default_gl() -> None:
    """Choose the headless GL backend unless the user did. Call it before anything imports mujoco:
    note that pytorch-kinematics (camera poses, so every policy) imports mujoco when it is imported,
    which is why evaluation and collection call this first."""
    os.environ.setdefault("MUJOCO_GL", DEFAULT_GL)


def import_mujoco() -> ModuleType:
    """Import mujoco with a headless GL backend; say which extra to install when it is missing."""
    default_gl()
    try:
        import mujoco
    except ImportError as e:
        raise ImportError(f"the simulator needs MuJoCo ({e}); install it with `pip install 'panoptes[sim]'`") from e
    return mujoco


def load_before_gl() -> None:
    """Import torchvision before the first GL context exists.

    Measured here (Mesa's EGL on the CPU, torchvision 0.29): importing torchvision *after* a MuJoCo
    GL context has been created segfaults inside torchvision's operator registration; importing it
    before is fine. Training and evaluation both import it (through timm), so we load it first.
    """
    import importlib.util

    if importlib.util.find_spec("torchvision") is not None:
        import torchvision  # noqa: F401


def check_rendering(mujoco: ModuleType) -> None:
    """Raise with the fix when MuJoCo has no usable offscreen GL backend."""
    from mujoco.rendering.classic import gl_context

    picked = getattr(gl_context, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", ""))
    fix = (
        f"Set MUJOCO_GL=egl (Debian packages {SYSTEM_PACKAGES['egl']}) or MUJOCO_GL=osmesa "
        f"({SYSTEM_PACKAGES['osmesa']}) in the environment, before anything imports mujoco."
    )
    if getattr(gl_context, "GLContext", None) is None:
        raise RuntimeError(f"MuJoCo has no offscreen OpenGL context (MUJOCO_GL={picked!r}). {fix}")
    if picked not in ("egl", "osmesa") and not os.environ.get("DISPLAY"):
        raise RuntimeError(
            f"mujoco was imported with MUJOCO_GL={picked!r} (before panoptes could default it to egl) and "
            f"there is no DISPLAY for a windowed context. {fix}"
        )
