"""One LIBERO task (robosuite 1.4 OffScreenRenderEnv), driven step by step from Rust
(storm::envs::libero). Installed by scripts/setup-libero.sh into a venv of its own.

Three things differ from using `libero.libero.benchmark` directly, each for a reason:

- The suites' task lists are read from LIBERO's own `benchmark/libero_suite_task_map.py`, loaded
  as a file: importing the `benchmark` package imports torch (a 5 GB CUDA wheel on PyPI) only to
  `torch.load` the init-state files. Task order is LIBERO's default (`task_order_index=0`, the
  listed order), which is the order of its published results.
- The init-state files (`init_files/<suite>/<task>.pruned_init`) are torch's zip format around a
  pickled float64 numpy array (50 states per task). `load_init_states` reads that pickle with an
  unpickler that admits numpy's array reconstruction only; scripts/check-libero-init-states.py
  compares it with `torch.load` on every file where torch is installed.
- LIBERO's first import asks on stdin for a dataset folder unless `config.yaml` exists. The
  setup script writes one inside the venv (`<venv>/libero-config`) and this module points
  `LIBERO_CONFIG_PATH` there before importing libero (a user's own setting wins), and fails
  with a message rather than waiting on a prompt.

Episodes follow LIBERO's evaluation (`libero/lifelong/metric.py`): `env.seed`, `reset()`,
`set_init_state(init_states[k])`, then a few zero-action settle steps (objects drop onto the
table), then the policy. Init state k = seed mod the number of states, so 50 seeds visit each
official init state once; the seed also fixes the fixtures' placement, which the init states
leave to LIBERO's sampler (see `reset`). Success is `check_success()` (every goal predicate of the BDDL file).

Frames are robosuite's raw OpenGL read-out (bottom row first, `macros.IMAGE_CONVENTION` =
"opengl"); reversing the rows is the upright image (verified on rendered text, see
src/envs/libero.rs). The Rust side does that during its one copy.
"""

import importlib.util
import io
import os
import pickle
import sys
import zipfile

import numpy as np

from storm_envs import render as _render
from storm_envs import shifts as _shifts

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
CAMERAS = ("agentview", "robot0_eye_in_hand")
ACTION_DIM = 7  # OSC_POSE end-effector delta (6) + gripper (1), each in [-1, 1]
# Proprioception as in LeRobot's LIBERO datasets and our HDF5 import: eef position (3),
# eef orientation as axis-angle (3), gripper finger positions (2).
PROPRIO_DIM = 8
# Full robot state, fixed order (recorded per dataset).
STATE_KEYS = ("robot0_joint_pos", "robot0_joint_vel", "robot0_eef_pos", "robot0_eef_quat",
              "robot0_gripper_qpos", "robot0_gripper_qvel")


# Scenery materials of LIBERO's arenas (floor, walls, tables); a texture shift gives each one
# present another texture from LIBERO's own pool (assets/textures), chosen among the files
# whose names fit the role (a floor gets a floor or tile texture, a wall a wall or plaster one).
SCENERY_MATERIALS = {
    "floor": ("floorplane",),
    "walls": ("walls_mat",),
    "table": ("table_texture", "living_room_table", "study_table", "coffee_table"),
}
_ROLE_WORDS = {
    "floor": ("floor", "tile"),
    "walls": ("wall", "plaster", "stucco"),
    "table": ("wood", "marble", "ceramic", "gotham", "canvas"),
}


def _texture_pool(role):
    files = sorted(f for f in os.listdir(os.path.join(_libero_root(), "assets", "textures"))
                   if f.endswith(".png"))
    fitting = [f for f in files if any(w in f for w in _ROLE_WORDS[role])]
    return fitting or files


def retexture(sim, rng):
    """Texture shift on a live robosuite sim, in place: each scenery material's RGB texture gets
    the pixels of another LIBERO texture, resized to the texture's own size (a compiled model
    cannot grow new textures), and is re-uploaded to the render context (the GL context keeps
    its own copy). Returns {role: texture file}."""
    import mujoco
    from PIL import Image

    model = sim.model._model
    folder = os.path.join(_libero_root(), "assets", "textures")
    ctx = getattr(sim, "_render_context_offscreen", None)
    params = {}
    for role, names in SCENERY_MATERIALS.items():
        for name in names:
            mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
            if mat < 0:
                continue
            tex = int(model.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB])
            if tex < 0:
                continue
            pool = _texture_pool(role)
            pick = pool[int(rng.integers(len(pool)))]
            w, h, c = int(model.tex_width[tex]), int(model.tex_height[tex]), int(model.tex_nchannel[tex])
            cube = int(model.tex_type[tex]) == int(mujoco.mjtTexture.mjTEXTURE_CUBE)
            face_h = w if cube else h  # a cube texture is 6 square faces stacked
            img = Image.open(os.path.join(folder, pick)).convert("RGBA" if c == 4 else "RGB")
            face = np.asarray(img.resize((w, face_h), Image.BILINEAR), dtype=np.uint8)
            data = np.tile(face, (h // face_h, 1, 1)) if cube else face
            adr = int(model.tex_adr[tex])
            model.tex_data[adr: adr + w * h * c] = data.reshape(-1)
            if ctx is not None:
                ctx.gl_ctx.make_current()
                mujoco.mjr_uploadTexture(model, ctx.con, tex)
            params[role] = pick
    if not params:
        raise RuntimeError("no scenery material to retexture in this LIBERO scene")
    return params


SUPPORT_MATERIALS = SCENERY_MATERIALS["table"] + SCENERY_MATERIALS["floor"]
_ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")


def add_distractor_pool(task_model, objects=False):
    """Append the hidden, render-only distractor bodies to robosuite's task model before it is
    compiled (no joints, contype = conaffinity = 0, alpha 0: physics and the ID frames are
    unchanged; MetaWorld's pool, shifts.py, is the same): the primitive pool, and with
    `objects` LIBERO's mesh pool (shifts.OBJECT_POOL). Group 1: robosuite renders visual geoms
    (group 1) and hides collision geoms (group 0)."""
    import xml.etree.ElementTree as ET

    for i in range(_shifts.DISTRACTOR_POOL):
        body = ET.SubElement(task_model.worldbody, "body", name=f"storm_distractor_{i}", pos="0 0 -2")
        ET.SubElement(body, "geom", name=f"storm_distractor_{i}", type="box", size="0.03 0.03 0.03",
                      rgba="0 0 0 0", contype="0", conaffinity="0", group="1")
    if objects:
        assets, bodies = _shifts.object_pool_mjcf()
        for a in assets:
            task_model.asset.append(a)
        for b in bodies:
            task_model.worldbody.append(b)


def place_libero_distractors(env, kind, count, rng, camera):
    """Distractor shift (`kind` distractors: primitives, objects: meshes) on a LIBERO scene whose
    init state is set: `count` of the pool's objects stand on the table (the floor in floor
    scenes), found by casting a ray down at each candidate, within 15 cm of the task objects'
    bounding box, clear of every object, fixture and robot geom, and inside `camera`'s view."""
    import mujoco

    sim = env.sim
    mdl, data = sim.model._model, sim.data._data
    mujoco.mj_forward(mdl, data)
    body = lambda n: mujoco.mj_name2id(mdl, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    pool_bodies = np.array([body(f"storm_distractor_{i}") for i in range(_shifts.DISTRACTOR_POOL)])
    if (pool_bodies < 0).any():
        raise RuntimeError("the distractor pool is not in this model (reset after add_distractor_pool)")
    pool_geoms = np.array([mdl.body_geomadr[b] for b in pool_bodies])
    mats = {mujoco.mj_name2id(mdl, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in SUPPORT_MATERIALS}
    mats.discard(-1)
    tables = {mujoco.mj_name2id(mdl, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in SCENERY_MATERIALS["table"]}
    tables.discard(-1)
    # The bodies that carry a table (else floor) material: a ray may hit their collision geoms,
    # which have no material, first.
    table_geoms = [g for g in range(mdl.ngeom) if mdl.geom_matid[g] in tables]
    support = table_geoms or [g for g in range(mdl.ngeom) if mdl.geom_matid[g] in mats]
    support = {int(mdl.geom_bodyid[g]) for g in support}
    if not support:
        raise RuntimeError("no table or floor geom to stand distractors on")
    # Bodies of the task (objects, fixtures with their moving parts) and of the robot.
    roots = set(env.obj_body_id.values())
    roots |= {b for b in range(mdl.nbody) if (mujoco.mj_id2name(mdl, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(_ROBOT_PREFIXES)}

    def is_task(b):
        while b > 0:
            if b in roots:
                return True
            b = mdl.body_parentid[b]
        return False

    task_geoms = [g for g in range(mdl.ngeom) if is_task(mdl.geom_bodyid[g])
                  and mdl.geom_rgba[g, 3] > 0 and mdl.geom_group[g] < 3]
    keep_out = [(data.geom_xpos[g, :2].copy(), float(mdl.geom_rbound[g])) for g in task_geoms]
    objects = np.array([data.xpos[b, :2] for b in env.obj_body_id.values()])
    lo, hi = objects.min(axis=0) - 0.15, objects.max(axis=0) + 0.15
    hit = np.zeros(1, dtype=np.int32)

    def surface(xy):
        dist = mujoco.mj_ray(mdl, data, np.array([xy[0], xy[1], 3.0]), np.array([0.0, 0.0, -1.0]),
                             None, 1, -1, hit)
        return 3.0 - dist if dist >= 0 and int(mdl.geom_bodyid[hit[0]]) in support else None

    cam = mujoco.mj_name2id(mdl, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if kind == "objects":
        looks = _shifts.ObjectPool(mdl, data).looks(count, rng)
    else:
        looks = _shifts.primitive_looks(pool_geoms, pool_bodies, rng)
    return _shifts.place_distractors(mdl, data, count, rng, looks, keep_out,
                                     ((lo[0], hi[0]), (lo[1], hi[1])), surface, [(cam, 1.0)])


def _ensure_config():
    if "LIBERO_CONFIG_PATH" not in os.environ:
        # Rust sets sys.executable to <venv>/bin/python (storm::envs::python).
        venv = os.path.dirname(os.path.dirname(os.path.abspath(sys.executable)))
        os.environ["LIBERO_CONFIG_PATH"] = os.path.join(venv, "libero-config")
    cfg = os.path.join(os.environ["LIBERO_CONFIG_PATH"], "config.yaml")
    if not os.path.isfile(cfg):
        raise FileNotFoundError(
            f"LIBERO config {cfg} does not exist; run scripts/setup-libero.sh (or set "
            "LIBERO_CONFIG_PATH to a folder with LIBERO's config.yaml)")
    return cfg


def _libero_root():
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            "no `libero` package in this venv; run scripts/setup-libero.sh and pass its venv "
            "(--python-venv .venv-libero)")
    return os.path.join(list(spec.submodule_search_locations)[0], "libero")


def _paths():
    _ensure_config()
    from libero.libero import get_libero_path

    return get_libero_path("bddl_files"), get_libero_path("init_states")


_TASK_MAP = None


def task_map():
    """{suite: [task name, ...]} from LIBERO's libero_suite_task_map.py, without torch."""
    global _TASK_MAP
    if _TASK_MAP is None:
        path = os.path.join(_libero_root(), "benchmark", "libero_suite_task_map.py")
        spec = importlib.util.spec_from_file_location("_libero_suite_task_map", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _TASK_MAP = {s: list(module.libero_task_map[s]) for s in SUITES}
    return _TASK_MAP


def suite_tasks(suite):
    tasks = task_map()
    if suite not in tasks:
        raise ValueError(f"unknown LIBERO suite {suite!r}; known: {', '.join(SUITES)}")
    return tasks[suite]


def resolve_task(suite, task):
    """A task given by index ("3") or by name -> (index, name)."""
    names = suite_tasks(suite)
    if str(task).isdigit():
        i = int(task)
        if i >= len(names):
            raise ValueError(f"{suite} has {len(names)} tasks (0..{len(names) - 1}); got index {i}")
        return i, names[i]
    if task not in names:
        raise ValueError(f"unknown {suite} task {task!r}; known: {', '.join(names)}")
    return names.index(task), task


def task_files(suite, name):
    bddl_dir, init_dir = _paths()
    return (os.path.join(bddl_dir, suite, name + ".bddl"),
            os.path.join(init_dir, suite, name + ".pruned_init"))


def instruction(bddl_file):
    """The task's language instruction as the env reports it (the BDDL `(:language ...)`)."""
    from libero.libero.envs import bddl_utils

    return bddl_utils.get_problem_info(bddl_file)["language_instruction"]


def list_tasks(suite):
    """[(index, name, instruction)] of one suite."""
    out = []
    for i, name in enumerate(suite_tasks(suite)):
        out.append((i, name, instruction(task_files(suite, name)[0])))
    return out


def task_init_states(suite, task):
    """The official init states of a task given by name or index."""
    _, name = resolve_task(suite, task)
    return load_init_states(task_files(suite, name)[1])


class _NumpyOnly(pickle.Unpickler):
    """The classes a torch-saved numpy array needs, and nothing else (no code runs)."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode"),
    }

    def find_class(self, module, name):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(
                f"{self.path}: unexpected object {module}.{name} in an init-state file "
                "(expected a numpy array saved with torch.save)")
        return super().find_class(module, name)


def load_init_states(path):
    """The (N, state size) float64 array in a LIBERO `.pruned_init` / `.init` file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such init-state file")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a torch zip archive (legacy torch.save format is not read)")
    with zipfile.ZipFile(path) as z:
        pkls = [n for n in z.namelist() if n.endswith("/data.pkl")]
        if len(pkls) != 1:
            raise ValueError(f"{path}: expected one */data.pkl member, found {pkls}")
        unpickler = _NumpyOnly(io.BytesIO(z.read(pkls[0])))
        unpickler.path = path
        states = unpickler.load()
    if not isinstance(states, np.ndarray) or states.ndim != 2:
        raise ValueError(f"{path}: expected a 2-d array of MuJoCo states, got {type(states).__name__}")
    return np.ascontiguousarray(states, dtype=np.float64)


class LiberoEnv:
    def __init__(self, suite, task, cameras, width, height, settle_steps, horizon):
        _ensure_config()
        from libero.libero.envs import OffScreenRenderEnv
        from robosuite.utils import transform_utils

        self.suite = suite
        self.index, self.task = resolve_task(suite, task)
        self.bddl_file, self.init_file = task_files(suite, self.task)
        self.init_states = load_init_states(self.init_file)
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown} for LIBERO; known: {', '.join(CAMERAS)}")
        self.cameras = list(cameras)
        self.width, self.height = int(width), int(height)
        self.settle_steps = int(settle_steps)
        self._quat2axisangle = transform_utils.quat2axisangle
        # robosuite refuses steps past its own horizon; ours (plus the settle steps) ends first.
        self.env = OffScreenRenderEnv(
            bddl_file_name=self.bddl_file,
            camera_names=self.cameras or ["agentview"],
            camera_heights=self.height,
            camera_widths=self.width,
            use_camera_obs=bool(self.cameras),
            horizon=int(horizon) + self.settle_steps + 1,
        )
        self.instruction = self.env.language_instruction
        self.init_index = -1
        self.shift_params = {}
        self._pool = False
        self._want_objects = False
        self.noise = _shifts.Noise()

    def info(self):
        return {
            "suite": self.suite,
            "task": self.task,
            "task_index": self.index,
            "instruction": self.instruction,
            "cameras": self.cameras,
            "orientations": ["flip-rows"] * len(self.cameras),
            "action_dim": ACTION_DIM,
            "proprio_dim": PROPRIO_DIM,
            "init_states": int(self.init_states.shape[0]),
            "sim_state_dim": int(self.init_states.shape[1]),
            "bddl_file": self.bddl_file,
            "init_file": self.init_file,
            "fps": float(self.env.env.control_freq),
        }

    def _observe(self, obs):
        images = self.noise([obs[c + "_image"] for c in self.cameras])
        proprio = np.concatenate([obs["robot0_eef_pos"], self._quat2axisangle(obs["robot0_eef_quat"]),
                                  obs["robot0_gripper_qpos"]]).astype(np.float64)
        state = np.concatenate([np.asarray(obs[k], dtype=np.float64).ravel() for k in STATE_KEYS])
        sim = np.asarray(self.env.get_sim_state(), dtype=np.float64)
        return images, proprio, state, sim

    def reset(self, seed, shifts=()):
        comps = _shifts.parse_components(shifts)
        kinds = [k for k, _, _ in comps]
        if "layout" in kinds:
            raise ValueError("layout shifts need a range the env draws from; LIBERO plays fixed init states")
        # The meshes cost ~10 s per model load, so only the resets that show them load them.
        self._want_objects = "objects" in kinds
        if ("distractors" in kinds or self._want_objects) and not self._pool:
            # From now on every model this env compiles carries the hidden primitive pool (and,
            # for the resets of an objects shift, the mesh pool).
            task_env = self.env.env
            original = task_env._load_model

            def load_model_with_pool():
                original()
                add_distractor_pool(task_env.model, objects=self._want_objects)

            task_env._load_model = load_model_with_pool
            self._pool = True
        # LIBERO's _load_model appends the articulated objects' open/close samplers to a list it
        # never clears, and every reset reloads the model; so the k-th reset draws k extra
        # numbers before placing the fixtures (which the init states do not cover: the cabinet
        # of LIBERO-90 task 0 moves by ~1 cm between two resets with one seed). Emptying the
        # list first leaves the samplers of the current model only (the duplicates set the same
        # joints from the same ranges) and makes the scene a function of the seed.
        self.env.env.object_property_initializers = []
        self.env.seed(int(seed))
        self.env.reset()
        # Every reset reloads the model, so the in-distribution scene needs no restoring and a
        # shift is applied to the fresh model (render-only fields: physics is untouched).
        import mujoco

        sim = self.env.env.sim
        model = sim.model._model
        named = []
        for kind, variant, severity in comps:
            rng = _shifts.shift_rng(seed, kind)
            name = _shifts.component_name(kind, variant, severity)
            if kind == "lighting":
                named.append((name, _shifts.apply_lighting(model, variant, rng, severity)))
            elif kind == "texture":
                named.append((name, retexture(sim, rng)))
            elif kind == "camera":
                ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.cameras or ["agentview"]]
                named.append((name, _shifts.perturb_cameras(model, ids, severity, rng)))
        self.init_index = int(seed) % self.init_states.shape[0]
        obs = self.env.set_init_state(self.init_states[self.init_index])
        for kind, variant, severity in comps:
            rng = _shifts.shift_rng(seed, kind)
            name = _shifts.component_name(kind, variant, severity)
            if kind == "robot":
                robot = self.env.env.robots[0]
                p = _shifts.perturb_joints(model, sim.data._data, np.asarray(robot._ref_joint_pos_indexes), severity, rng)
                sim.forward()
                named.append((name, p))
            elif kind in ("distractors", "objects"):
                # Placed once the init state has put the objects where they start.
                count = _shifts.distractor_count(variant, severity)
                named.append((name, place_libero_distractors(self.env.env, kind, count, rng, "agentview")))
            elif kind == "language":
                named.append((name, {"paraphrase": severity}))
        noise = [(v, s_) for k, v, s_ in comps if k == "noise"]
        self.noise = _shifts.Noise(_shifts.FrameNoise(noise[0][0], noise[0][1], seed) if noise else None)
        if noise:
            named.append((_shifts.component_name("noise", *noise[0]), self.noise.noise.params()))
        if any(k in kinds for k in ("robot", "distractors", "objects", "camera")):
            obs = self.env.regenerate_obs_from_state(self.env.get_sim_state())
        order = {_shifts.component_name(*c): i for i, c in enumerate(comps)}
        named.sort(key=lambda kv: order[kv[0]])
        zero = np.zeros(ACTION_DIM)
        for _ in range(self.settle_steps):
            obs, _r, _d, _i = self.env.step(zero)
        self.shift_params = {"init_state": self.init_index, **(_shifts.combine(named) if named else {})}
        return self._observe(obs)

    def step(self, action):
        obs, reward, _done, _info = self.env.step(np.asarray(action, dtype=np.float64))
        success = bool(self.env.check_success())
        images, proprio, state, sim = self._observe(obs)
        return images, proprio, state, sim, float(reward), success, False

    def set_state(self, sim_state):
        """Observe a flattened MuJoCo state (LIBERO's regenerate_obs_from_state) -> the
        observation tuple + whether the goal holds."""
        sim_state = np.asarray(sim_state, dtype=np.float64)
        expected = self.init_states.shape[1]
        if sim_state.shape != (expected,):
            raise ValueError(f"{self.task}: a state has {expected} values, got {sim_state.shape[0]}")
        obs = self.env.regenerate_obs_from_state(sim_state)
        return (*self._observe(obs), bool(self.env.check_success()))

    def _seg_state(self):
        """(renderer, entities, body lut) for the current model. LIBERO reloads the model at
        every reset, so both are rebuilt when the model object changes."""
        model = self.env.env.sim.model._model
        if getattr(self, "_seg_model", None) is not model:
            if getattr(self, "_seg_renderer", None) is not None:
                self._seg_renderer.close()
            settings = {"msaa_samples": 0, "shadows": False, "reflection": False, "skybox": False}
            self._seg_renderer = _render.Renderer(model, self.width, self.height, settings)
            robot = [model.body(b).name for b in range(model.nbody)
                     if model.body(b).name.startswith(("robot0_", "mount0_", "gripper0_"))]
            names = {}
            for b in range(1, model.nbody):
                if model.body_parentid[b] == 0:
                    n = model.body(b).name
                    if n.startswith("storm_distractor_"):
                        continue  # entity_table names storm's own bodies "distractor"
                    # akita_black_bowl_1_main -> "akita black bowl": the object's noun phrase.
                    stem = n[: -len("_main")] if n.endswith("_main") else n
                    parts = stem.split("_")
                    while parts and parts[-1].isdigit():
                        parts.pop()
                    names[n] = " ".join(parts) or n
            self._seg_entities = _render.entity_table(model, robot, names)
            self._seg_model = model
        return self._seg_renderer, *self._seg_entities

    def mask_entities(self):
        """The entity table of the current scene's instance masks (render.entity_table): the
        Panda, its mount and gripper are "robot arm", every other top-level body (the table,
        each object and fixture) its own entity, named by its body without `_<n>_main`."""
        return self._seg_state()[1]

    def masks(self):
        """Per camera, upright (H, W) uint8 entity ids of the current state (0 = background),
        rendered by storm's own segmentation renderer on robosuite's model."""
        import mujoco

        renderer, _entities, lut = self._seg_state()
        model, data = self.env.env.sim.model._model, self.env.env.sim.data._data
        out = []
        for cam in self.cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            out.append(_render.oriented(lut[renderer.render_body_ids(data, cid)], _render.ORIENT_FLIP_ROWS))
        return out

    def close(self):
        if getattr(self, "_seg_renderer", None) is not None:
            self._seg_renderer.close()
            self._seg_renderer = None
        if self.env is not None:
            self.env.close()
            self.env = None
