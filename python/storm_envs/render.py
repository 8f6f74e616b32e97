"""Offscreen MuJoCo rendering with an explicit, recorded recipe.

Why not `env.render()`: gymnasium's renderer (1) makes its GL context current only when one env
owns several viewers, so two envs in one thread corrupt each other's frames (Metaworld#448,
reproduced: mean pixel error 97); (2) decides anti-aliasing when the context is created, out of
our control; (3) flips every frame in numpy. Here each env owns one GL context, makes it current
before every frame, and hands out the raw OpenGL buffer (bottom row first); the Rust side applies
the orientation while making its one copy.
"""

import mujoco
import numpy as np

# MetaWorld's corner cameras are mounted upside down: after the usual vertical OpenGL flip their
# frames are still rotated by 180 degrees (robot-ecosystem.md 1.2; LeRobot flips both axes). A
# vertical-only flip would mirror the scene left-right. The other cameras are upright.
ROTATED_180 = frozenset({"corner", "corner2", "corner3", "corner4"})

# (raw buffer row order is bottom-up)  upright: flip rows;  rotated: flip columns only.
ORIENT_FLIP_ROWS = "flip-rows"
ORIENT_FLIP_COLS = "flip-cols"


def orientation(camera):
    return ORIENT_FLIP_COLS if camera in ROTATED_180 else ORIENT_FLIP_ROWS


def oriented(raw, how):
    """Plain-numpy twin of the Rust orientation copy (for Python users and the benchmark)."""
    return np.ascontiguousarray(raw[::-1] if how == ORIENT_FLIP_ROWS else raw[:, ::-1])


def prepare_model(model, settings, width, height):
    """Settings that must be in the model before the GL context exists (offscreen size, MSAA)."""
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    model.vis.quality.offsamples = int(settings["msaa_samples"])
    if not settings["shadows"]:
        model.light_castshadow[:] = 0


class Renderer:
    """One GL context + scene for one model; `render(data, camera)` -> raw (H, W, 3) uint8."""

    def __init__(self, model, width, height, settings):
        self.width, self.height = int(width), int(height)
        self.settings = dict(settings)
        prepare_model(model, self.settings, self.width, self.height)
        self.model = model
        self.gl = mujoco.GLContext(self.width, self.height)
        self.gl.make_current()
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(bool(self.settings["reflection"]))
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = int(bool(self.settings["skybox"]))
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.rect = mujoco.MjrRect(0, 0, self.width, self.height)

    def render(self, data, camera_id):
        """A fresh raw frame (bottom row first). A new array per call, so a frame handed to the
        caller is never overwritten by the next render."""
        # Always: another env in this thread may have made its own context current since.
        self.gl.make_current()
        self.camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        mujoco.mjr_render(self.rect, self.scene, self.con)
        out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(out, None, self.rect, self.con)
        return out

    def close(self):
        if self.con is not None:
            self.gl.make_current()
            self.con.free()
            self.con = None
        if self.gl is not None:
            self.gl.free()
            self.gl = None
