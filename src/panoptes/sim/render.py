"""Headless rendering of many cameras in one pass.

EGL (or OSMesa) on a CPU, EGL on a GPU: ``backend.import_mujoco`` picks EGL unless ``MUJOCO_GL`` says
otherwise. One pass = one scene update, then every camera drawn into its own tile of one offscreen
buffer and a single read-back. Moving only the camera between tiles is exact because the scene has
no headlight (every camera sees the same lights). On Mesa's CPU driver the single read-back saves
about a quarter of the time of rendering cameras one by one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from panoptes.sim.backend import check_rendering, import_mujoco, load_before_gl


class MultiCameraRenderer:
    """``render(data) -> (N_cam, H, W, 3)`` RGB uint8 for ``cameras`` in their order.

    Enlarges the model's offscreen buffer (``model.vis.global_.offwidth/offheight``) when the tiles
    need more room.
    """

    def __init__(self, model, cameras: Sequence[str], width: int, height: int, shadows: bool = False) -> None:
        mujoco = import_mujoco()
        check_rendering(mujoco)
        load_before_gl()
        from mujoco.rendering.classic import gl_context

        self._mj = mujoco
        if not (8 <= width <= 4096 and 8 <= height <= 4096):
            raise ValueError(f"render size must be between 8 and 4096 pixels, got {width}x{height}")
        self.camera_names = list(cameras)
        self.width, self.height = int(width), int(height)
        self._ids = []
        for name in self.camera_names:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                known = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
                raise KeyError(f"the scene has no camera {name!r}; cameras: {known}")
            self._ids.append(cid)
        n = max(len(self._ids), 1)
        self.columns = max(1, min(n, 4096 // self.width, math.ceil(math.sqrt(n * self.height / self.width))))
        self.rows = math.ceil(n / self.columns)
        if self.rows * self.height > 4096:
            raise ValueError(f"{n} cameras at {width}x{height} do not fit a 4096-pixel offscreen buffer")
        buf_w, buf_h = self.columns * self.width, self.rows * self.height
        vis = model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, buf_w), max(vis.offheight, buf_h)
        self._model = model
        self._gl = gl_context.GLContext(vis.offwidth, vis.offheight)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._option = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._buffer = np.empty((buf_h, buf_w, 3), dtype=np.uint8)
        self._full = mujoco.MjrRect(0, 0, buf_w, buf_h)
        # Tile k's viewport; OpenGL's origin is the bottom-left corner.
        self._rects = []
        for k in range(len(self._ids)):
            r, c = divmod(k, self.columns)
            self._rects.append(mujoco.MjrRect(c * self.width, buf_h - (r + 1) * self.height, self.width, self.height))

    def render(self, data, out: np.ndarray | None = None) -> np.ndarray:
        n = len(self._ids)
        if out is None:
            out = np.empty((n, self.height, self.width, 3), dtype=np.uint8)
        if n == 0:
            return out
        mj, m = self._mj, self._model
        self._gl.make_current()
        self._cam.fixedcamid = self._ids[0]
        mj.mjv_updateScene(m, data, self._option, None, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene)
        for k, cid in enumerate(self._ids):
            if k:
                self._cam.fixedcamid = cid
                mj.mjv_updateCamera(m, data, self._cam, self._scene)
            mj.mjr_render(self._rects[k], self._scene, self._con)
        mj.mjr_readPixels(self._buffer, None, self._full, self._con)
        image = self._buffer[::-1]  # read-back rows are bottom-up
        for k in range(n):
            r, c = divmod(k, self.columns)
            out[k] = image[r * self.height : (r + 1) * self.height, c * self.width : (c + 1) * self.width]
        return out

    def close(self) -> None:
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> MultiCameraRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL library may already be gone
            pass
