"""Offscreen frames of the scene, straight into the numpy layout the caller wants.

``mujoco.Renderer`` costs about 0.1 ms a frame at 224 px beyond MuJoCo's own render and
read-back on this machine: it copies the render flags, switches the GL context, builds a
camera, and flips the rows with an overlapping numpy assignment (a temporary copy and a
copy back). An env renders every step, so ``OffscreenCamera`` does only MuJoCo's work
and puts the frame into the layout asked for: (H, W, 3) for a detector or a human, (3, H, W)
planes for the policy. Where the driver has ``GL_MESA_pack_invert`` (Mesa, the software
renderer of a headless machine included) OpenGL reads the rows top first, and no frame needs
flipping; elsewhere one OpenCV flip does it. The pixels are the same as ``mujoco.Renderer``'s.
"""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software renderer (llvmpipe) rasterises on one worker thread per core unless told
# otherwise; the hand-offs cost more than the threads give at the policy's frame sizes. On
# the calling thread an env step takes a sixth less CPU at 64 px and about the same at 224 px
# (medians of interleaved rounds, benchmarks/parts/env_speed.py "render threads"), and a launched
# system with every core busy collects 5-9% more steps/s (docs/simulation.md). An 800 px
# frame renders sooner on threads when cores are idle: whoever wants that sets LP_NUM_THREADS
# before start. Mesa reads it when a process makes its first GL context; other drivers ignore it.
os.environ.setdefault("LP_NUM_THREADS", "0")
import mujoco  # noqa: E402

from actors.sim.view_culling import OutOfView  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402

GL_PACK_INVERT_MESA = 0x8758  # GL_MESA_pack_invert's pixel-store flag: glReadPixels gives the top row first


class OffscreenCamera:
    """Renders ``model`` at ``height`` x ``width`` from a model camera (by id) or a free ``MjvCamera``."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_geom: int = 10000,
                 upright_reads: bool = True, cull_out_of_view: bool = True):
        if width < 1 or height < 1:
            raise ConfigError(f"a {width}x{height} frame has no pixels; ask for a width and height of 1 or more")
        if mujoco.GLContext is None:
            raise ConfigError(f"MUJOCO_GL = {os.environ.get('MUJOCO_GL')!r} gives MuJoCo no OpenGL context; "
                              "use MUJOCO_GL=egl (headless) or glfw (with a display)")
        self.height, self.width = height, width
        self._model = model
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        try:
            self._context = frame_sized_context(model, width, height)
        except mujoco.FatalError as error:
            self._gl.free()
            self._gl = None
            if "framebuffer" not in str(error).lower():
                raise
            raise ConfigError(f"the GL driver cannot make a {width}x{height} frame buffer ({error}); "
                              "ask for a smaller frame") from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._fixed: dict[int, mujoco.MjvCamera] = {}
        # A model camera's frames leave out the geoms it cannot see (actors/sim/view_culling.py):
        # the same pixels, at 48 px in 0.4 of the time.
        self.cull_out_of_view = cull_out_of_view
        self._out_of_view: dict[int, OutOfView] = {}
        # The read-back buffer. OpenGL's rows run bottom to top unless the driver inverts the read.
        self._read = np.empty((height, width, 3), np.uint8)
        self._upright = np.empty((height, width, 3), np.uint8)
        self.reads_upright = upright_reads and invert_reads()  # this context only; others keep theirs

    def render(self, data: mujoco.MjData, camera: int | mujoco.MjvCamera) -> np.ndarray:
        """A new (H, W, 3) RGB uint8 frame."""
        raw = self.render_raw(data, camera, cull=self.cull_out_of_view)
        return raw.copy() if self.reads_upright else cv2.flip(raw, 0)

    def render_planes(self, data: mujoco.MjData, camera: int | mujoco.MjvCamera) -> np.ndarray:
        """A new (3, H, W) uint8 frame, one plane per colour (what the policy's encoder takes)."""
        upright = self.render_raw(data, camera, cull=self.cull_out_of_view)
        if not self.reads_upright:
            upright = cv2.flip(upright, 0, self._upright)
        planes = np.empty((3, self.height, self.width), np.uint8)
        cv2.split(upright, [planes[0], planes[1], planes[2]])
        return planes

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        # Left to the garbage collector, the MjrContext would free its textures and buffers in
        # whatever GL context is current, by ids that every context numbers alike: another
        # camera's. That camera then renders garbage. close() frees them in this one (not at
        # interpreter exit, when the EGL bindings are already torn down and nothing renders).
        if getattr(self, "_gl", None) is not None and not sys.is_finalizing():
            self.close()

    def render_raw(self, data: mujoco.MjData, camera: int | mujoco.MjvCamera, cull: bool = False) -> np.ndarray:
        """The frame as OpenGL reads it (the top row first where ``reads_upright``, else the bottom
        row first), in a buffer that the next call overwrites. Without ``cull``, MuJoCo's work and
        nothing else (what a benchmark's floor is measured with); with it, a model camera's scene
        leaves out the geoms outside its view (the same pixels)."""
        if self._gl is None:
            raise RuntimeError("this OffscreenCamera is closed")
        view, out_of_view = camera, None
        if not isinstance(camera, mujoco.MjvCamera):
            if camera not in self._fixed:
                self._fixed[camera] = fixed_camera(camera)
                self._out_of_view[camera] = OutOfView(self._model, camera, self.width / self.height, self._option)
            view, out_of_view = self._fixed[camera], self._out_of_view[camera]
        if cull and out_of_view is not None:
            out_of_view.update_scene(data, self._option, view, self._scene)
        else:
            mujoco.mjv_updateScene(self._model, data, self._option, None, view, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        self._gl.make_current()  # 4 us; another renderer in this process may have switched it
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._read, None, self._rect, self._context)
        return self._read


def frame_sized_context(model: mujoco.MjModel, width: int, height: int) -> mujoco.MjrContext:
    """A rendering context whose offscreen buffer is the frame's size.

    MuJoCo sizes the buffer from the model's ``<global offwidth offheight>``: the largest frame
    any camera of the model renders (the detector's 800 px). The software renderer works over
    the whole buffer each frame: with a 224 px frame in an 800 px buffer, an env step costs about
    a tenth more CPU (benchmarks/parts/env_speed.py, "buffer size"). The pixels are the same.
    """
    visual = model.vis.global_
    model_size = visual.offwidth, visual.offheight
    visual.offwidth, visual.offheight = width, height
    try:
        return mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
    finally:
        visual.offwidth, visual.offheight = model_size


def invert_reads() -> bool:
    """Ask the current GL context to read rows top first (``GL_MESA_pack_invert``). -> whether it will."""
    try:
        from OpenGL import GL

        if b"GL_MESA_pack_invert" not in (GL.glGetString(GL.GL_EXTENSIONS) or b"").split():
            return False
        GL.glPixelStorei(GL_PACK_INVERT_MESA, 1)
        return True
    except Exception:  # noqa: BLE001 - any GL binding that cannot do it leaves the frames to the flip
        return False


def fixed_camera(camera_id: int) -> mujoco.MjvCamera:
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
    camera.fixedcamid = camera_id
    return camera
