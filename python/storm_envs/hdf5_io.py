"""LIBERO / robomimic HDF5 demonstration files, read for storm::envs::hdf5.

The layouts: docs/simulators.md#hdf5-demonstrations.

Two layouts share the robomimic container (data/demo_<i>/{obs/*, actions, states, rewards, dones}):

LIBERO's scripts/create_dataset.py ("libero"):
    data                attrs: env_name, problem_info (JSON, has "language_instruction"),
                        env_args (JSON), bddl_file_name, num_demos, total
    data/demo_<i>/obs   agentview_rgb, eye_in_hand_rgb (T, H, W, 3) uint8; ee_pos (T,3),
                        ee_ori (T,3), gripper_states (T,2), joint_states (T,7)
    Its obs[k] is recorded *after* env.step(actions[k]), i.e. in the state states[k+1]; the state
    after the last action is not stored. rewards and dones are 0 except 1 on the last step of
    every demo (the script writes them so; collect_demonstration.py keeps only demos that
    completed the task).

robomimic's own (dataset_states_to_obs.py, "robomimic"):
    data                attrs: env_args (JSON, has "env_name"), total
    data/demo_<i>/obs   agentview_image, robot0_eye_in_hand_image (T, H, W, 3) uint8;
                        robot0_eef_pos (T,3), robot0_eef_quat (T,4, x y z w), robot0_gripper_qpos (T,2)
    Its obs[k] is rendered from states[k]; rewards are the env's sparse task reward of the next
    state (1 = solved).

Everything is checked in the constructor, for every demo, before anything is read in full, so an
import either has all it needs or fails without writing.
"""

import json
import os
import re

import numpy as np

LAYOUTS = {
    "libero": {
        # obs key -> our camera name (robosuite's camera names).
        "cameras": {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"},
        # Proprioception as in LeRobot's LIBERO datasets: eef position, eef axis-angle, gripper qpos.
        "proprio": ("ee_pos", "ee_ori", "gripper_states"),
        "obs_after_action": True,
    },
    "robomimic": {
        "cameras": {"agentview_image": "agentview", "robot0_eye_in_hand_image": "robot0_eye_in_hand"},
        "proprio": ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"),
        "obs_after_action": False,
    },
}


class ImportError_(ValueError):
    """A file storm cannot import, with the reason in one line (the Rust side prints it)."""


def _attr(attrs, key, default=None):
    if key not in attrs:
        return default
    v = attrs[key]
    return v.decode() if isinstance(v, bytes) else v


def _json_attr(path, attrs, key):
    text = _attr(attrs, key, "") or ""
    try:
        return json.loads(text) if text else {}
    except json.JSONDecodeError as e:
        raise ImportError_(f"{path}: data.attrs['{key}'] is not JSON ({e})")


def quat2axisangle(q):
    """robosuite's transform_utils.quat2axisangle, row-wise, quaternions as (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    w = np.clip(q[:, 3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    angle = 2.0 * np.arccos(w)
    out = np.zeros((q.shape[0], 3))
    ok = ~np.isclose(den, 0.0)
    out[ok] = q[ok, :3] * (angle[ok] / den[ok])[:, None]
    return out


class RobomimicFile:
    def __init__(self, path):
        import h5py

        self.path = path
        try:
            self.f = h5py.File(path, "r")
        except OSError as e:
            raise ImportError_(f"{path}: not a readable HDF5 file ({e})")
        if "data" not in self.f:
            raise ImportError_(f"{path}: no 'data' group (not a robomimic / LIBERO demonstration file)")
        data = self.f["data"]
        demos = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
        if not demos:
            raise ImportError_(f"{path}: no data/demo_<i> groups")
        self.demos = sorted(demos, key=lambda k: int(k.split("_")[1]))
        problem = _json_attr(path, data.attrs, "problem_info")
        env_args = _json_attr(path, data.attrs, "env_args")
        self.instruction = problem.get("language_instruction", "")
        if isinstance(self.instruction, list):
            self.instruction = " ".join(self.instruction)
        self.env_name = str(_attr(data.attrs, "env_name", "") or env_args.get("env_name", ""))
        kwargs = env_args.get("env_kwargs", {}) if isinstance(env_args.get("env_kwargs"), dict) else {}
        self.bddl = str(_attr(data.attrs, "bddl_file_name", "") or kwargs.get("bddl_file_name", ""))
        # The task is what the file says it is: LIBERO's task names are its BDDL files' stems
        # (scene prefix + instruction); without the BDDL name, the instruction as LIBERO spells
        # it in task names; robomimic files name their env. The file name is only the caller's
        # last resort (create_dataset.py names its output after the suite folder).
        if self.bddl:
            self.task = os.path.splitext(os.path.basename(self.bddl.replace("\\", "/")))[0]
        elif self.instruction:
            self.task = "_".join(self.instruction.split())
        else:
            self.task = str(env_args.get("env_name", ""))
        # robosuite's macros.IMAGE_CONVENTION when the file was made: "opengl" frames are the raw
        # bottom-up read-out (LIBERO's create_dataset.py); files without the attribute predate
        # it and were written the same way.
        self.image_convention = str(_attr(data.attrs, "macros_image_convention", "opengl"))
        if self.image_convention not in ("opengl", "opencv"):
            raise ImportError_(f"{path}: data.attrs['macros_image_convention'] is "
                               f"{self.image_convention!r}, expected 'opengl' or 'opencv'")
        self._check_all()

    def _check_all(self):
        data = self.f["data"]
        first = self.demos[0]
        if "obs" not in data[first]:
            raise ImportError_(
                f"{self.path}: data/{first} has no obs/ group: a raw collection file (LIBERO's "
                f"collect_demonstration.py); make the observations first with LIBERO's "
                f"scripts/create_dataset.py (robomimic: dataset_states_to_obs.py)")
        keys = set(data[first]["obs"].keys())
        self.layout = None
        for name, spec in LAYOUTS.items():
            if keys & (set(spec["cameras"]) | set(spec["proprio"])):
                self.layout = name
                break
        if self.layout is None:
            raise ImportError_(
                f"{self.path}: data/{first}/obs has neither LIBERO's keys (agentview_rgb, ee_pos, ...) "
                f"nor robomimic's (agentview_image, robot0_eef_pos, ...): it has {sorted(keys)}")
        spec = LAYOUTS[self.layout]
        self.camera_keys = [c for c in spec["cameras"] if c in keys]
        self.proprio_keys = spec["proprio"]
        self.obs_after_action = spec["obs_after_action"]
        image_hw = None
        for name in self.demos:
            g = data[name]
            where = f"{self.path}: data/{name}"
            if "obs" not in g:
                raise ImportError_(f"{where} has no obs/ group (data/{first} has one)")
            obs = g["obs"]
            missing = [k for k in list(self.camera_keys) + list(self.proprio_keys) if k not in obs]
            if missing:
                raise ImportError_(f"{where}/obs lacks {', '.join(missing)}"
                                   + (f" (data/{first} has them)" if name != first else ""))
            if "actions" not in g:
                raise ImportError_(f"{where} has no actions")
            t = g["actions"].shape[0]
            lengths = {f"obs/{k}": obs[k].shape[0] for k in list(self.camera_keys) + list(self.proprio_keys)}
            for k in ("states", "rewards", "dones"):
                if k in g:
                    lengths[k] = g[k].shape[0]
            bad = {k: n for k, n in lengths.items() if n != t}
            if bad:
                raise ImportError_(f"{where}: actions have {t} rows but {bad}")
            for c in self.camera_keys:
                shape = obs[c].shape
                if len(shape) != 4 or shape[3] != 3:
                    raise ImportError_(f"{where}/obs/{c} has shape {shape}, expected (T, H, W, 3)")
                if image_hw is None:
                    image_hw = shape[1:3]
                elif shape[1:3] != image_hw:
                    raise ImportError_(f"{where}/obs/{c} is {shape[1]}x{shape[2]}, "
                                       f"earlier frames {image_hw[0]}x{image_hw[1]}")

    def info(self):
        spec = LAYOUTS[self.layout]
        return {
            "demos": self.demos,
            "instruction": self.instruction,
            "env_name": self.env_name,
            "bddl_file_name": self.bddl,
            "task": self.task,
            "layout": self.layout,
            "cameras": [spec["cameras"][c] for c in self.camera_keys],
            "image_convention": self.image_convention,
        }

    def demo(self, name):
        g = self.f["data"][name]
        obs = g["obs"]
        images = [np.ascontiguousarray(obs[c][()], dtype=np.uint8) for c in self.camera_keys]
        parts = []
        for k in self.proprio_keys:
            v = np.asarray(obs[k][()], dtype=np.float64)
            # robomimic stores the eef orientation as a quaternion; LeRobot's 8-d LIBERO state
            # (and LIBERO's own ee_ori) is its axis-angle.
            parts.append(quat2axisangle(v) if k.endswith("_quat") else v)
        proprio = np.concatenate(parts, axis=1)
        skip = set(LAYOUTS[self.layout]["cameras"]) | set(self.proprio_keys)
        low_dim = sorted(k for k in obs.keys()
                         if k not in skip and obs[k].ndim == 2 and "depth" not in k)
        t = proprio.shape[0]
        state = (np.concatenate([np.asarray(obs[k][()], dtype=np.float64) for k in low_dim], axis=1)
                 if low_dim else np.zeros((t, 0)))
        if "states" in g:
            states = np.asarray(g["states"][()], dtype=np.float64).reshape(t, -1)
            if self.obs_after_action:
                # Frame k shows states[k+1]; the state after the last action is not in the file.
                sim = np.full_like(states, np.nan)
                sim[:-1] = states[1:]
            else:
                sim = states
        else:
            sim = np.zeros((t, 0))
        rewards = np.asarray(g["rewards"][()], dtype=np.float64).reshape(-1) if "rewards" in g else np.zeros(t)
        # Solved from the first step with a positive reward on (latched, as live episodes are):
        # the one success signal these files carry. dones also mark the end of unsuccessful
        # demos, so they are not used.
        success = np.maximum.accumulate(rewards > 0).astype(np.float64) if t else np.zeros(0)
        return {
            "images": images,
            "proprio": np.ascontiguousarray(proprio),
            "state": np.ascontiguousarray(state),
            "state_keys": low_dim,
            "sim_state": np.ascontiguousarray(sim),
            "actions": np.ascontiguousarray(g["actions"][()], dtype=np.float32),
            "rewards": np.ascontiguousarray(rewards),
            "success": np.ascontiguousarray(success),
        }

    def close(self):
        self.f.close()
