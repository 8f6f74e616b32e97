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
# frames are still rotated by 180 degrees (docs/simulators.md#cameras-and-render-recipes; LeRobot
# flips both axes). A vertical-only flip would mirror the scene left-right. The other cameras are
# upright.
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

    def render_body_ids(self, data, camera_id):
        """Which body each pixel shows (through its geoms and visible sites), raw (bottom row
        first), int32, -1 where nothing is drawn.

        MuJoCo's segmentation mode (what `mujoco.Renderer.enable_segmentation_rendering` sets):
        each geom is drawn flat in a colour that encodes its scene index + 1. The flags are set
        for this one frame only, so the RGB frames are unaffected. With MSAA (the `default`
        render preset) edge pixels blend two codes; a blend that decodes to no visible geom
        becomes -1, one that lands on another geom's code is a one-pixel error at an edge.
        Sites count: MetaWorld draws the gripper's fingertips as sites of the hand's bodies."""
        self.gl.make_current()
        self.camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        flags = self.scene.flags
        saved = (flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR])
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self.rect, self.scene, self.con)
            out = np.empty((self.height, self.width, 3), dtype=np.uint8)
            mujoco.mjr_readPixels(out, None, self.rect, self.con)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = saved
        code = out[..., 0].astype(np.int64) + (out[..., 1].astype(np.int64) << 8) + (out[..., 2].astype(np.int64) << 16)
        n = self.scene.ngeom
        lut = np.full(n + 2, -1, dtype=np.int32)
        m = self.model
        for g in self.scene.geoms[:n]:
            if g.segid < 0:
                continue
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = m.geom_bodyid[g.objid]
            elif g.objtype == mujoco.mjtObj.mjOBJ_SITE:
                lut[g.segid + 1] = m.site_bodyid[g.objid]
        return lut[np.where(code <= n, code, n + 1)]

    def close(self):
        if self.con is not None:
            self.gl.make_current()
            self.con.free()
            self.con = None
        if self.gl is not None:
            self.gl.free()
            self.gl = None


def entity_table(model, robot_root_bodies, names):
    """Group a model's bodies into the entities an instruction names, for instance masks.

    Every body belongs to the subtree of one child of the world body (`body_rootid`); an entity
    is such a subtree: the robot's subtrees (`robot_root_bodies`) are one entity, "robot arm"
    (links, gripper, pedestal); every other subtree with at least one geom is its own entity,
    named by `names` (root body name -> noun) or else by its root body's name. Geoms of the
    world body itself (floor, walls of the arena), and mocap bodies (invisible weld targets),
    are background (id 0). Returns (entities, body -> entity id lookup; index -1 = nothing drawn).
    """
    roots = {}
    for b in range(1, model.nbody):
        roots.setdefault(int(model.body_rootid[b]), []).append(b)
    robot = {int(model.body_rootid[model.body(n).id]) for n in robot_root_bodies}
    geom_root = np.asarray(model.body_rootid)[np.asarray(model.geom_bodyid)]
    entities = []
    lut = np.zeros(model.nbody + 1, dtype=np.uint8)  # index -1 (nothing drawn) -> background
    def add(name, root_ids):
        body_ids = [b for r in sorted(root_ids) for b in roots[r]]
        geoms = int(np.isin(geom_root, list(root_ids)).sum())
        if geoms == 0:
            return
        eid = len(entities) + 1
        if eid > 255:
            raise ValueError("more than 255 entities do not fit u8 masks")
        entities.append({"id": eid, "name": name, "bodies": [model.body(b).name for b in body_ids], "geoms": geoms})
        lut[body_ids] = eid
    add("robot arm", robot)
    for r in sorted(roots):
        if r in robot or model.body_mocapid[r] >= 0:
            continue
        root_name = model.body(r).name
        # storm's own distractor bodies (shifts.py) are named storm_distractor_<i>.
        noun = "distractor" if root_name.startswith("storm_distractor_") else root_name
        add(names.get(root_name, noun or f"body {r}"), {r})
    return entities, lut
