"""Run-time out-of-distribution scenes for MetaWorld (docs/simulators.md#visual-shifts).

`Scene(env)` recompiles the env's model once, through MjSpec, with extra *render-only* content:
a pool of distractor bodies (no joints, contype = conaffinity = 0, hidden with alpha 0) and
materials over extra table/floor textures shipped with MetaWorld. It then swaps that model into
the env. Because the additions have no joints and never collide, nq/nv and the physics are those
of the original model (checked here and, trajectory by trajectory, in tests/bridge.rs); because
the bodies are appended after all existing ones, every existing body/geom/site id is unchanged.

`Scene.apply(kind, level, rng)` first restores every field it may touch to the values saved at
construction (so one process serves ID and OOD episodes alike; restoring gives pixel-identical
frames), then draws the shift's parameters from `rng`:

- lighting: dark | bright | coloured | side. Light colour/direction and the headlight are read at
  every frame, so no recompilation (re-aiming needs mj_forward for light_xdir).
- texture: the table and the floor each get another texture. Swapping `geom_matid` rather than
  `mat_texid` because the GL context keeps its own copy of mat_texid made at context creation
  (swap invisible until re-uploaded), while geom materials are read from the model per frame.
- distractors: easy | medium | hard = 1 | 3 | 10 primitive objects of random shape, size and
  colour, placed on the table clear of every task geom.
"""

import os

import mujoco
import numpy as np

DISTRACTOR_POOL = 10
DISTRACTOR_COUNTS = {"easy": 1, "medium": 3, "hard": 10}
LIGHTING_LEVELS = ("dark", "bright", "coloured", "side")

# Table and floor textures that MetaWorld ships but that its default scene does not use
# (the ID scene has wood2 on the table and floor2 on the floor).
_TABLE_TEXTURES = ("darkwood", "granite", "marble", "metal1", "navy_blue", "brick1", "wood4", "light_wood_v2")
_FLOOR_TEXTURES = ("floor1", "marble", "granite", "brick1", "plaster1", "wood1")

# Table top: the `tablelink` body sits at (0, 0.6, 0) with a 1.4 x 0.8 m box whose top is z = 0.
_TABLE_X = (-0.55, 0.55)
_TABLE_Y = (0.32, 0.95)
_SHAPES = ("box", "cylinder", "sphere", "capsule", "ellipsoid")
_HIDE = np.array([0.0, 0.0, 0.0, 0.0])  # alpha 0: MuJoCo skips the geom when building the scene
_NOT_TASK_BODIES = ("world", "tablelink", "RetainingWall")


def shift_rng(seed):
    """The shift's own random stream for an episode seed, so shift parameters do not depend on
    how many draws the simulator made."""
    return np.random.default_rng([int(seed), 0x5348494654])


def apply_lighting(mdl, level, rng):
    """Lighting shift `level` on any MjModel, in place (lights and headlight are read at every
    frame, so no recompilation); returns the drawn parameters. Shared by MetaWorld's Scene and
    the LIBERO env."""
    nl = mdl.nlight
    if level == "dark":
        scale = rng.uniform(0.1, 0.3)
        mdl.light_diffuse[:] *= scale
        mdl.light_specular[:] *= scale
        amb = rng.uniform(0.05, 0.15)
        mdl.vis.headlight.ambient[:] = amb
        mdl.vis.headlight.diffuse[:] *= scale
        return {"diffuse_scale": float(scale), "headlight_ambient": float(amb)}
    if level == "bright":
        scale = rng.uniform(1.8, 2.6)
        mdl.light_diffuse[:] = np.clip(mdl.light_diffuse * scale, 0, 1)
        amb = rng.uniform(0.6, 0.8)
        mdl.vis.headlight.ambient[:] = amb
        return {"diffuse_scale": float(scale), "headlight_ambient": float(amb)}
    if level == "coloured":
        colour = rng.uniform(0.2, 1.0, size=3)
        colour /= colour.max()
        mdl.light_diffuse[:] = np.clip(mdl.light_diffuse * colour * 2.0, 0, 1)
        mdl.vis.headlight.ambient[:] = mdl.vis.headlight.ambient * colour
        return {"colour": colour.tolist()}
    if level == "side":
        # Low, grazing light from a random azimuth, headlight dimmed so the direction shows.
        az = rng.uniform(0, 2 * np.pi, size=nl)
        el = rng.uniform(0.15, 0.35, size=nl)
        dirs = np.stack([np.cos(az), np.sin(az), -el], axis=1)
        mdl.light_dir[:] = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        mdl.light_diffuse[:] = np.clip(mdl.light_diffuse * 2.2, 0, 1)
        mdl.vis.headlight.ambient[:] = 0.15
        return {"azimuth": az.tolist(), "elevation": el.tolist()}
    raise ValueError(f"unknown lighting level {level!r}: expected one of {', '.join(LIGHTING_LEVELS)}")


def _texture_dir():
    import metaworld

    return os.path.join(os.path.dirname(metaworld.__file__), "assets", "textures")


class Scene:
    def __init__(self, env):
        self.env = env
        self.has_textures = False
        self._build(textures=False)

    def ensure_textures(self):
        """Recompile with the texture pool the first time a texture shift is asked for (decoding
        and uploading 14 textures costs seconds, which ID-only runs should not pay). Returns True
        when the model was replaced, so the caller rebuilds its renderer."""
        if self.has_textures:
            return False
        self._build(textures=True)
        self.has_textures = True
        return True

    def _build(self, textures):
        env = self.env
        old_model, old_data = env.model, env.data
        spec = mujoco.MjSpec.from_file(env.model_name)
        texdir = _texture_dir()
        table_names = _TABLE_TEXTURES if textures else ()
        floor_names = _FLOOR_TEXTURES if textures else ()
        for name in table_names:
            spec.add_texture(name=f"storm_table_{name}", type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                             file=os.path.join(texdir, f"{name}.png"))
            mat = spec.add_material(name=f"storm_table_{name}", shininess=0.3, specular=0.5)
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"storm_table_{name}"
        for name in floor_names:
            spec.add_texture(name=f"storm_floor_{name}", type=mujoco.mjtTexture.mjTEXTURE_2D,
                             file=os.path.join(texdir, f"{name}.png"))
            mat = spec.add_material(name=f"storm_floor_{name}", shininess=0.3, specular=0.5,
                                    texrepeat=[12, 12])
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"storm_floor_{name}"
        for i in range(DISTRACTOR_POOL):
            body = spec.worldbody.add_body(name=f"storm_distractor_{i}", pos=[0.0, 0.0, -2.0])
            body.add_geom(name=f"storm_distractor_{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[0.03, 0.03, 0.03], rgba=_HIDE, contype=0, conaffinity=0, group=0)
        model = spec.compile()
        if (model.nq, model.nv, model.nu, model.nmocap) != (old_model.nq, old_model.nv, old_model.nu, old_model.nmocap):
            raise RuntimeError("render-only additions changed the physics dimensions")
        # Carry over what the env changed in its compiled model since loading: the offscreen
        # size, and the task-specific body/site placements reset_model made (same ids, as the
        # additions come after every existing element).
        model.vis.global_.offwidth = old_model.vis.global_.offwidth
        model.vis.global_.offheight = old_model.vis.global_.offheight
        model.body_pos[: old_model.nbody] = old_model.body_pos
        model.body_quat[: old_model.nbody] = old_model.body_quat
        model.site_pos[: old_model.nsite] = old_model.site_pos
        model.site_quat[: old_model.nsite] = old_model.site_quat
        data = mujoco.MjData(model)
        data.qpos[:] = old_data.qpos
        data.qvel[:] = old_data.qvel
        data.mocap_pos[:] = old_data.mocap_pos
        data.mocap_quat[:] = old_data.mocap_quat
        env.model, env.data = model, data
        # The recompiled model carries the XML weld offsets again; MetaWorld zeroes them at
        # construction, and without this the mocap drags the hand off and the expert fails.
        env.reset_mocap_welds()
        mujoco.mj_forward(model, data)

        self.model = model
        g = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        m = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, n)  # noqa: E731
        table_mat = m("table_wood")
        floor_mat = m("basic_floor")
        self.table_geoms = np.flatnonzero(model.geom_matid == table_mat)
        self.floor_geoms = np.flatnonzero(model.geom_matid == floor_mat)
        self.table_mats = [m(f"storm_table_{n}") for n in table_names]
        self.floor_mats = [m(f"storm_floor_{n}") for n in floor_names]
        self.d_geoms = np.array([g(f"storm_distractor_{i}") for i in range(DISTRACTOR_POOL)])
        self.d_bodies = model.geom_bodyid[self.d_geoms]
        not_task = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in _NOT_TASK_BODIES}
        not_task |= set(self.d_bodies.tolist())
        # Geoms a distractor must keep clear of: everything visible that is not the scenery.
        self.task_geoms = np.array([i for i in range(model.ngeom)
                                    if model.geom_bodyid[i] not in not_task and model.geom_rgba[i, 3] > 0
                                    and model.geom_group[i] < 3])
        self._saved = self._snapshot()

    # Fields a shift may change; saved once, restored before every episode.
    def _snapshot(self):
        mdl = self.model
        return {
            "light_diffuse": mdl.light_diffuse.copy(),
            "light_specular": mdl.light_specular.copy(),
            "light_ambient": mdl.light_ambient.copy(),
            "light_dir": mdl.light_dir.copy(),
            "head_ambient": mdl.vis.headlight.ambient.copy(),
            "head_diffuse": mdl.vis.headlight.diffuse.copy(),
            "head_specular": mdl.vis.headlight.specular.copy(),
            "geom_matid": mdl.geom_matid.copy(),
            "geom_rgba": mdl.geom_rgba.copy(),
            "geom_type": mdl.geom_type.copy(),
            "geom_size": mdl.geom_size.copy(),
            "geom_rbound": mdl.geom_rbound.copy(),
            "body_pos": mdl.body_pos.copy(),
            "body_quat": mdl.body_quat.copy(),
        }

    def restore(self):
        mdl, s = self.model, self._saved
        mdl.light_diffuse[:] = s["light_diffuse"]
        mdl.light_specular[:] = s["light_specular"]
        mdl.light_ambient[:] = s["light_ambient"]
        mdl.light_dir[:] = s["light_dir"]
        mdl.vis.headlight.ambient[:] = s["head_ambient"]
        mdl.vis.headlight.diffuse[:] = s["head_diffuse"]
        mdl.vis.headlight.specular[:] = s["head_specular"]
        mdl.geom_matid[:] = s["geom_matid"]
        # Only the distractors' own rows: MetaWorld moves task bodies in reset_model, and those
        # moves must survive.
        d, b = self.d_geoms, self.d_bodies
        mdl.geom_rgba[d] = s["geom_rgba"][d]
        mdl.geom_type[d] = s["geom_type"][d]
        mdl.geom_size[d] = s["geom_size"][d]
        mdl.geom_rbound[d] = s["geom_rbound"][d]
        mdl.body_pos[b] = s["body_pos"][b]
        mdl.body_quat[b] = s["body_quat"][b]

    def apply(self, kind, level, rng, cameras=()):
        """Restore the ID scene, then apply shift `kind` ("none" | "lighting" | "texture" |
        "distractors") at `level`, drawing every parameter from the numpy Generator `rng`.
        Every camera in `cameras`, (model camera id, width / height) pairs, must see every
        distractor. Returns a dict of the
        drawn parameters (recorded with the episode)."""
        self.restore()
        if kind == "none":
            params = {}
        elif kind == "lighting":
            params = self._lighting(level, rng)
        elif kind == "texture":
            if not self.has_textures:
                raise RuntimeError("texture shift before ensure_textures()")
            params = self._texture(rng)
        elif kind == "distractors":
            params = self._distractors(level, rng, cameras)
        else:
            raise ValueError(f"unknown shift kind {kind!r}: expected none, lighting, texture, distractors")
        mujoco.mj_forward(self.model, self.env.data)
        return params

    def _lighting(self, level, rng):
        return apply_lighting(self.model, level, rng)

    def _texture(self, rng):
        t = int(rng.integers(len(self.table_mats)))
        f = int(rng.integers(len(self.floor_mats)))
        self.model.geom_matid[self.table_geoms] = self.table_mats[t]
        self.model.geom_matid[self.floor_geoms] = self.floor_mats[f]
        return {"table": _TABLE_TEXTURES[t], "floor": _FLOOR_TEXTURES[f]}

    def _distractors(self, level, rng, cameras=()):
        if level not in DISTRACTOR_COUNTS:
            raise ValueError(f"unknown distractor level {level!r}: expected easy, medium, hard")
        mdl, data = self.model, self.env.data
        mujoco.mj_forward(mdl, data)  # task bodies were just moved by reset_model
        keep_out = [(data.geom_xpos[i, :2], mdl.geom_rbound[i]) for i in self.task_geoms
                    if data.geom_xpos[i, 2] > -0.2]
        # The goal marker is a site, not a geom: keep it visible too.
        for s in range(mdl.nsite):
            if mdl.site_rgba[s, 3] > 0 and mdl.site_group[s] < 3:
                keep_out.append((data.site_xpos[s, :2], 0.04))
        # MetaWorld's table top is the plane z = 0 over a fixed rectangle.
        return place_distractors(mdl, data, DISTRACTOR_COUNTS[level], rng, self.d_geoms, self.d_bodies,
                                 keep_out, (_TABLE_X, _TABLE_Y), lambda xy: 0.0, cameras)


def visible(mdl, data, point, radius, cameras):
    """Is a sphere at `point` inside every camera's image, with a margin? A distractor out of
    frame would make the episode an unshifted one without anyone noticing. `cameras`: (model
    camera id, width / height) pairs."""
    for c, aspect in cameras:
        rel = data.cam_xmat[c].reshape(3, 3).T @ (point - data.cam_xpos[c])
        depth = -rel[2]  # MuJoCo cameras look along their -z axis
        if depth <= radius:
            return False
        half_y = np.tan(np.deg2rad(mdl.cam_fovy[c]) / 2)  # fovy is the vertical angle
        if (abs(rel[0]) + radius > 0.85 * half_y * aspect * depth
                or abs(rel[1]) + radius > 0.85 * half_y * depth):
            return False
    return True


def place_distractors(mdl, data, count, rng, pool_geoms, pool_bodies, keep_out, region, surface, cameras):
    """Show `count` of the hidden render-only pool bodies as primitive objects of random shape,
    size and colour: each at the candidate (of up to 400 drawn in `region`, an (x range, y range)
    pair) that keeps farthest from `keep_out` ((xy, radius) pairs) and from the ones already
    placed, stopping at the first with 1 cm of clearance, among those every camera sees.
    `surface(xy)` is the support height there, or None where nothing may stand. Returns the
    drawn parameters."""
    placed, out = [], []
    for k in range(count):
        shape = _SHAPES[int(rng.integers(len(_SHAPES)))]
        size, half_h, radius = _shape_size(shape, rng)
        best, best_gap = None, -np.inf
        for _ in range(400):
            xy = np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
            z = surface(xy)
            if z is None or not visible(mdl, data, np.array([xy[0], xy[1], z + half_h]), radius, cameras):
                continue
            gap = min([np.linalg.norm(xy - c) - r - radius for c, r in keep_out + placed] or [np.inf])
            if gap > best_gap:
                best, best_gap, best_z = xy, gap, z
            if gap > 0.01:
                break
        if best is None:
            raise RuntimeError(f"no support position for a distractor is visible from cameras {list(cameras)}")
        gi, bi = pool_geoms[k], pool_bodies[k]
        yaw = rng.uniform(0, 2 * np.pi)
        rgba = np.append(rng.uniform(0.05, 1.0, size=3), 1.0)
        mdl.geom_type[gi] = getattr(mujoco.mjtGeom, f"mjGEOM_{shape.upper()}")
        mdl.geom_size[gi] = size
        mdl.geom_rbound[gi] = np.linalg.norm(size) if shape in ("box", "ellipsoid") else radius + half_h
        mdl.geom_rgba[gi] = rgba
        mdl.body_pos[bi] = [best[0], best[1], best_z + half_h]
        mdl.body_quat[bi] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        placed.append((best, radius))
        out.append({"shape": shape, "pos": [float(best[0]), float(best[1]), float(best_z + half_h)],
                    "size": [float(x) for x in size], "rgba": rgba.tolist(), "clearance": float(best_gap)})
    return {"objects": out}


def _shape_size(shape, rng):
    """MuJoCo size triple, half-height above the table, footprint radius."""
    if shape == "box":
        s = rng.uniform(0.015, 0.045, size=3)
        return s, s[2], float(np.hypot(s[0], s[1]))
    if shape == "cylinder":
        r, h = rng.uniform(0.015, 0.04), rng.uniform(0.02, 0.06)
        return np.array([r, h, 0.0]), h, r
    if shape == "sphere":
        r = rng.uniform(0.015, 0.04)
        return np.array([r, 0.0, 0.0]), r, r
    if shape == "capsule":
        r, h = rng.uniform(0.012, 0.03), rng.uniform(0.01, 0.04)
        return np.array([r, h, 0.0]), h + r, r
    s = rng.uniform(0.015, 0.045, size=3)  # ellipsoid
    return s, s[2], float(max(s[0], s[1]))
