#!/usr/bin/env python3
"""The bridge benchmark's plain-Python twin: the loop `storm doctor --bench` runs through pyo3,
run here without Rust (same storm_envs classes, same expert, same orientation copy).

    .venv/bin/python scripts/bench-bridge.py [--steps 200] [--task pick-place-v3] [--size 224]

Prints frames/s of step + render for the fast and the default render recipe.
"""

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))

from storm_envs import metaworld_env, render  # noqa: E402

RECIPES = {
    "none": None,  # no camera: the per-step cost without rendering
    "fast": dict(shadows=False, msaa_samples=0, reflection=False, skybox=False),
    "default": dict(shadows=True, msaa_samples=4, reflection=True, skybox=True),
}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--task", default="pick-place-v3")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--camera", default="corner2")
    a = p.parse_args()
    print("| loop | recipe | task | size | steps | frames/s | ms/frame |")
    print("|---|---|---|---|---|---|---|")
    for name, settings in RECIPES.items():
        cams = [a.camera] if settings else []
        env = metaworld_env.MetaWorldEnv(a.task, cams, a.size, a.size, settings or RECIPES["fast"])
        env.reset(0)
        env.step(env.expert_action())  # warm-up: first frame, lazy allocations
        done, seed = 0, 1
        env.reset(seed)
        t = time.perf_counter()
        while done < a.steps:
            images, _proprio, _state, _sim, _r, _success, truncated = env.step(env.expert_action())
            if images:
                _ = render.oriented(images[0], env.orientations[0])  # the copy the Rust side makes
            done += 1
            if truncated:
                seed += 1
                env.reset(seed)
        dt = time.perf_counter() - t
        env.close()
        print(f"| python | {name} | {a.task} | {a.size} | {a.steps} | {a.steps / dt:.1f} | {1000 * dt / a.steps:.1f} |")


if __name__ == "__main__":
    main()
