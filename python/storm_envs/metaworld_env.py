"""One MetaWorld v3 task, driven step by step from Rust (storm::envs::metaworld).

Real seeding: MetaWorld ignores `reset(seed=...)` and, once `set_task` froze a rand_vec, replays
one initial state forever; with the rand_vec unfrozen but not "seeded" it draws from the global
`np.random` (irreproducible). Here every reset does `env.seed(seed)` with `seeded_rand_vec`, so
object and goal positions are a function of the seed alone (two envs, same seed: same scene).

The observation is the goal-observable 39-d vector (the scripted experts need the goal slot).
Frames come from our own renderer (render.py), raw; the Rust side orients them.
"""

import pickle
import warnings

import mujoco
import numpy as np

from storm_envs import render as _render
from storm_envs import shifts as _shifts

# MetaWorld's scripted policies use proportional gains that overshoot on purpose, and move()
# warns "Constant(s) may be too high" whenever a component leaves [-1, 1], i.e. on most steps of
# every collect and rollout. The env clips actions to [-1, 1] itself, which is how the experts
# are meant to run, so the warning tells a user nothing to act on: it is silenced here, for that
# message from that module only.
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high",
                        category=UserWarning, module=r"metaworld\.policies\.policy")

HORIZON = 500  # MetaWorld's max_path_length; a 501st step raises ValueError
# Proprioception: hand position (3) and gripper opening (1), obs[0:4], as LeRobot's agent_pos.
PROPRIO_DIM = 4


def task_names():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return list(ALL_V3_ENVIRONMENTS.keys())


class MetaWorldEnv:
    def __init__(self, task, cameras, width, height, settings):
        import metaworld
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"unknown MetaWorld task {task!r}; known: {', '.join(ALL_V3_ENVIRONMENTS)}")
        cls = ALL_V3_ENVIRONMENTS[task]
        self.task = task
        # render_mode=None: gymnasium's renderer is never used (see render.py for why).
        self.env = cls(width=int(width), height=int(height))
        data = dict(env_cls=cls, rand_vec=np.zeros(0),  # replaced at every reset (seeded_rand_vec)
                    partially_observable=False)
        self.env.set_task(metaworld.Task(env_name=task, data=pickle.dumps(data)))
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.scene = _shifts.Scene(self.env)
        model = self.env.model
        names = [model.camera(i).name for i in range(model.ncam)]
        unknown = [c for c in cameras if c not in names]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown} for {task}; known: {', '.join(names)}")
        self.cameras = list(cameras)
        self.camera_ids = [names.index(c) for c in self.cameras]
        self.orientations = [_render.orientation(c) for c in self.cameras]
        self.width, self.height, self.settings = int(width), int(height), dict(settings)
        self.renderer = None
        self._make_renderer()
        self.policy = ENV_POLICY_MAP[task]()
        self.action_dim = int(self.env.action_space.shape[0])
        self.last_obs = None
        self.shift_params = {}
        self.noise = _shifts.Noise()

    def _make_renderer(self):
        self._entities = None  # a replaced model has other bodies
        if self.renderer is not None:
            self.renderer.close()
        if self.cameras:
            self.renderer = _render.Renderer(self.env.model, self.width, self.height, self.settings)

    def info(self):
        m = self.env.model
        return {
            "task": self.task,
            "cameras": self.cameras,
            "orientations": self.orientations,
            "action_dim": self.action_dim,
            "obs_dim": int(self.env.observation_space.shape[0]),
            "nq": int(m.nq), "nv": int(m.nv), "nmocap": int(m.nmocap),
            "horizon": HORIZON,
            "fps": float(self.env.metadata.get("render_fps", 80)),
        }

    def _observe(self, obs):
        d = self.env.data
        images = self.noise([self.renderer.render(d, c) for c in self.camera_ids]) if self.renderer else []
        sim = np.concatenate([d.qpos, d.qvel, d.mocap_pos.ravel(), d.mocap_quat.ravel()])
        state = np.ascontiguousarray(obs, dtype=np.float64)
        return images, state[:PROPRIO_DIM].copy(), state, sim

    def reset(self, seed, shifts=()):
        comps = _shifts.parse_components(shifts)
        kinds = [k for k, _, _ in comps]
        replaced = "texture" in kinds and self.scene.ensure_textures()
        replaced |= "objects" in kinds and self.scene.ensure_objects()
        if replaced:
            self._make_renderer()  # the model was replaced; its GL context must follow
        env = self.env
        env.seed(int(seed))
        named = []
        layout = [c for c in comps if c[0] == "layout"]
        if layout:
            named.append((_shifts.component_name(*layout[0]), self._reset_beyond_range(seed, layout[0][2])))
        else:
            env.reset()
        robot = [c for c in comps if c[0] == "robot"]
        if robot:
            named.append((_shifts.component_name(*robot[0]), self._perturb_arm(seed, robot[0][2])))
        # apply() ends with mj_forward. That matters beyond the shift: several MetaWorld tasks
        # move bodies in reset_model (drawer, door, button box, ...) without a forward pass, so
        # the observation reset() returns and a frame rendered from it show the previous layout.
        # The observation is recomputed from the forwarded state (frame stack = current, as
        # MetaWorld's reset does) so the first image, state and expert input agree.
        named += self.scene.apply(comps, seed, [(c, self.width / self.height) for c in self.camera_ids])
        noise = [(v, s_) for k, v, s_ in comps if k == "noise"]
        self.noise = _shifts.Noise(_shifts.FrameNoise(noise[0][0], noise[0][1], seed) if noise else None)
        if noise:
            named.append((_shifts.component_name("noise", *noise[0]), self.noise.noise.params()))
        named += [(_shifts.component_name(*c), {"paraphrase": c[2]}) for c in comps if c[0] == "language"]
        order = {_shifts.component_name(*c): i for i, c in enumerate(comps)}
        named.sort(key=lambda kv: order[kv[0]])
        self.shift_params = _shifts.combine(named) if named else {}
        env._prev_obs = env._get_curr_obs_combined_no_goal().copy()
        obs = env._get_obs()
        self.last_obs = obs
        return self._observe(obs)

    def _reset_beyond_range(self, seed, severity):
        """reset() with the task's reset vector drawn beyond its training range: from the range
        widened by 25 severity % about its centre, rejecting draws inside the original range
        (reset_model may draw several times, e.g. until goal and object are apart)."""
        env = self.env
        space = env._random_reset_space
        lo, hi = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        widen = 1.0 + 0.25 * severity
        rng = _shifts.shift_rng(seed, "layout")
        drawn = []

        def draw():
            for _ in range(1000):
                v = rng.uniform(centre - widen * half, centre + widen * half)
                if np.any((v < lo) | (v > hi)):
                    break
            drawn.append(v)
            env._last_rand_vec = v
            return v

        env._get_state_rand_vec = draw
        try:
            env.reset()
        finally:
            del env._get_state_rand_vec
        return {"widen": widen, "rand_vec": drawn[-1].tolist(), "draws": len(drawn)}

    def _perturb_arm(self, seed, severity):
        """Arm joints perturbed after reset; the mocap target is moved onto the hand so the weld
        holds the perturbed pose instead of pulling the arm back."""
        env, m, d = self.env, self.env.model, self.env.data
        adr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"right_j{i}")] for i in range(7)]
        params = _shifts.perturb_joints(m, d, np.asarray(adr), severity, _shifts.shift_rng(seed, "robot"))
        mujoco.mj_forward(m, d)
        hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        d.mocap_pos[0] = d.xpos[hand]
        d.mocap_quat[0] = d.xquat[hand]
        mujoco.mj_forward(m, d)
        env.init_tcp = env.tcp_center
        return params

    def step(self, action):
        obs, reward, _terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        self.last_obs = obs
        images, proprio, state, sim = self._observe(obs)
        return images, proprio, state, sim, float(reward), bool(info["success"] >= 1.0), bool(truncated)

    def expert_action(self):
        """The scripted expert's action for the current state (metaworld.policies)."""
        return np.asarray(self.policy.get_action(self.last_obs), dtype=np.float32)

    def mask_entities(self):
        """The entity table of this task's instance masks (render.entity_table): the Sawyer's
        subtree is "robot arm", `tablelink` the table, every other top-level body its own entity."""
        if getattr(self, "_entities", None) is None:
            self._entities = _render.entity_table(self.env.model, ["right_arm_base_link"], _BODY_NOUNS)
        return self._entities[0]

    def masks(self):
        """Per camera, upright (H, W) uint8 entity ids of the current state (0 = background)."""
        self.mask_entities()
        lut = self._entities[1]
        out = []
        for cam, how in zip(self.camera_ids, self.orientations):
            ids = self.renderer.render_body_ids(self.env.data, cam)
            out.append(_render.oriented(lut[ids], how))
        return out

    def render_only(self):
        """Frames of the current state without stepping (for benchmarks and doctor)."""
        return self._observe(self.last_obs)[0]

    def close(self):
        # Explicitly, before the interpreter shuts down: EGL objects freed from __del__ at
        # finalisation print EGLError tracebacks.
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()


def expert_action(task, state):
    """The scripted expert of `task` on an observation vector (the 39-d `environment_state` a
    frame records): MetaWorld's policies are functions of the observation alone, so a policy
    object outside any env gives the same action as `MetaWorldEnv.expert_action`."""
    policy = _EXPERTS.get(task)
    if policy is None:
        # Imported here, as in MetaWorldEnv: importing metaworld costs half a second.
        from metaworld.policies import ENV_POLICY_MAP

        policy = _EXPERTS[task] = ENV_POLICY_MAP[task]()
    return np.asarray(policy.get_action(np.asarray(state, dtype=np.float64)), dtype=np.float32)


_EXPERTS = {}

# Top-level MetaWorld bodies whose XML name is not the noun an instruction uses for them.
_BODY_NOUNS = {"tablelink": "table", "RetainingWall": "wall"}
