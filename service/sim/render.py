"""Offscreen MuJoCo rendering through a fixed model camera: colour, depth and geom ids.

The OpenGL backend is EGL (headless, on the CPU through Mesa) unless MUJOCO_GL names another
one. The context is made here rather than by `mujoco.Renderer`, which fixes its backend when
mujoco is first imported, by whichever module that was.

Images come out top row first (OpenGL reads bottom row first).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render on the CPU through EGL (Mesa)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fidex.service.sim_loading import HEADLESS_HINT, SimUnavailable  # noqa: E402

MAX_SCENE_GEOMS = 1000  # an SO-100 scene draws ~25 geoms


class SimRenderError(SimUnavailable):
    """No OpenGL context could be made, or the image does not fit the model's framebuffer."""


def _gl_context(width: int, height: int):
    backend = os.environ.get("MUJOCO_GL", "egl").strip().lower()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend == "glfw":
            from mujoco.glfw import GLContext
        else:
            raise SimRenderError(f"MUJOCO_GL={backend!r}: use egl (headless), osmesa or glfw")
        return GLContext(width, height)
    except (ImportError, RuntimeError, OSError) as err:
        if isinstance(err, SimRenderError):
            raise
        raise SimRenderError(f"cannot open an OpenGL context with MUJOCO_GL={backend!r} ({err}); "
                             f"{HEADLESS_HINT}") from err


class OffscreenRenderer:
    """Renders `model` at width x height px; the model's offscreen framebuffer must be at least that big."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise SimRenderError(f"{width}x{height} px exceeds the model's offscreen framebuffer "
                                 f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")
        self.width, self.height = width, height
        self._model = model
        self._gl = _gl_context(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # 1 at the near plane, 0 at the far
        self._scene = mujoco.MjvScene(model, maxgeom=MAX_SCENE_GEOMS)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._perturb = mujoco.MjvPerturb()

    def rgb(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption) -> np.ndarray:
        """RGB uint8 (height, width, 3)."""
        self._draw(data, camera_id, option, segment=False)
        out = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(out, None, self._rect, self._context)
        return np.flipud(out)

    def depth(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption) -> np.ndarray:
        """Distance along the optical axis (m), float32 (height, width); the far plane where nothing is."""
        self._draw(data, camera_id, option, segment=True)  # flat ids draw faster and depth is the same
        buffer = np.empty((self.height, self.width), np.float32)
        mujoco.mjr_readPixels(None, buffer, self._rect, self._context)
        extent = self._model.stat.extent
        near, far = self._model.vis.map.znear * extent, self._model.vis.map.zfar * extent
        # Reversed z: the buffer holds 1 at `near` and 0 at `far`, hyperbolic in between.
        depth = far * near / (buffer.astype(np.float64) * (far - near) + near)
        return np.flipud(depth).astype(np.float32)

    def geom_ids(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption) -> np.ndarray:
        """The model geom id seen at each pixel, int32 (height, width), -1 where no geom is."""
        self._draw(data, camera_id, option, segment=True)
        colours = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(colours, None, self._rect, self._context)
        colours = colours.astype(np.int32)
        segment = colours[:, :, 0] + (colours[:, :, 1] << 8) + (colours[:, :, 2] << 16)  # 0: background
        lookup = np.full(self._scene.ngeom + 1, -1, np.int32)
        for k in range(self._scene.ngeom):
            geom = self._scene.geoms[k]
            if geom.objtype == int(mujoco.mjtObj.mjOBJ_GEOM) and geom.segid >= 0:
                lookup[geom.segid + 1] = geom.objid
        return np.flipud(lookup[np.clip(segment, 0, self._scene.ngeom)])

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

    def _draw(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption, segment: bool) -> None:
        if self._context is None:
            raise SimRenderError("the renderer is closed")
        self._gl.make_current()
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(self._model, data, option, self._perturb, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segment
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segment
        mujoco.mjr_render(self._rect, self._scene, self._context)
