"""LIBERO / robomimic HDF5 demonstration files, read for storm::envs::hdf5 (robot-ecosystem.md 3.4).

Layout (LIBERO's scripts/create_dataset.py):
    data                attrs: env_name, problem_info (JSON, has "language_instruction"),
                        env_args (JSON), bddl_file_name, num_demos, total
    data/demo_<i>       attrs: num_samples, model_file, init_state
        obs/agentview_rgb, obs/eye_in_hand_rgb        (T, H, W, 3) uint8
        obs/ee_pos (T,3), obs/ee_ori (T,3), obs/gripper_states (T,2), obs/joint_states (T,7), ...
        actions (T, 7), states (T, S), robot_states (T, R), rewards (T,), dones (T,)
"""

import json
import re

import numpy as np

# robomimic obs key -> our camera name (robosuite's camera names).
CAMERAS = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"}
# Proprioception as in LeRobot's LIBERO datasets: eef position, eef axis-angle, gripper qpos.
PROPRIO_KEYS = ("ee_pos", "ee_ori", "gripper_states")


def _attr(attrs, key, default=None):
    if key not in attrs:
        return default
    v = attrs[key]
    return v.decode() if isinstance(v, bytes) else v


class RobomimicFile:
    def __init__(self, path):
        import h5py

        self.path = path
        self.f = h5py.File(path, "r")
        if "data" not in self.f:
            raise ValueError(f"{path}: no 'data' group (not a robomimic file)")
        data = self.f["data"]
        demos = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
        if not demos:
            raise ValueError(f"{path}: no data/demo_<i> groups")
        self.demos = sorted(demos, key=lambda k: int(k.split("_")[1]))
        problem = json.loads(_attr(data.attrs, "problem_info", "{}") or "{}")
        self.instruction = problem.get("language_instruction", "")
        if isinstance(self.instruction, list):
            self.instruction = " ".join(self.instruction)
        self.env_name = str(_attr(data.attrs, "env_name", ""))
        self.bddl = str(_attr(data.attrs, "bddl_file_name", ""))
        # robosuite's macros.IMAGE_CONVENTION when the file was made: "opengl" frames are the raw
        # bottom-up read-out (LIBERO's create_dataset.py); files without the attribute predate
        # it and were written the same way.
        self.image_convention = str(_attr(data.attrs, "macros_image_convention", "opengl"))
        if self.image_convention not in ("opengl", "opencv"):
            raise ValueError(f"{path}: data.attrs['macros_image_convention'] is "
                             f"{self.image_convention!r}, expected 'opengl' or 'opencv'")
        first = data[self.demos[0]]["obs"]
        self.cameras = [c for c in CAMERAS if c in first]
        missing = [k for k in PROPRIO_KEYS if k not in first]
        if missing:
            raise ValueError(f"{path}: {self.demos[0]}/obs lacks {missing}")

    def info(self):
        return {
            "demos": self.demos,
            "instruction": self.instruction,
            "env_name": self.env_name,
            "bddl_file_name": self.bddl,
            "cameras": [CAMERAS[c] for c in self.cameras],
            "image_convention": self.image_convention,
        }

    def demo(self, name):
        g = self.f["data"][name]
        obs = g["obs"]
        images = [np.ascontiguousarray(obs[c][()], dtype=np.uint8) for c in self.cameras]
        proprio = np.concatenate([np.asarray(obs[k][()], dtype=np.float64) for k in PROPRIO_KEYS], axis=1)
        low_dim = sorted(k for k in obs.keys()
                         if k not in CAMERAS and k not in PROPRIO_KEYS and obs[k].ndim == 2 and "depth" not in k)
        t = proprio.shape[0]
        state = (np.concatenate([np.asarray(obs[k][()], dtype=np.float64) for k in low_dim], axis=1)
                 if low_dim else np.zeros((t, 0)))
        sim = np.asarray(g["states"][()], dtype=np.float64).reshape(t, -1) if "states" in g else np.zeros((t, 0))
        dones = np.asarray(g["dones"][()]).reshape(-1) if "dones" in g else np.zeros(t)
        rewards = np.asarray(g["rewards"][()], dtype=np.float64).reshape(-1) if "rewards" in g else np.zeros(t)
        return {
            "images": images,
            "proprio": np.ascontiguousarray(proprio),
            "state": np.ascontiguousarray(state),
            "state_keys": low_dim,
            "sim_state": np.ascontiguousarray(sim),
            "actions": np.ascontiguousarray(g["actions"][()], dtype=np.float32),
            "rewards": np.ascontiguousarray(rewards),
            "dones": np.ascontiguousarray(dones, dtype=np.float64),
        }

    def close(self):
        self.f.close()
