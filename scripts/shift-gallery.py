"""Render one frame per shift and severity (docs/shifts.md): a strip per shift kind, the ID frame
first, then each severity, at 112 px, as palette PNGs in docs/img/shifts/.

    python scripts/shift-gallery.py metaworld OUT_DIR     (in the MetaWorld venv)
    python scripts/shift-gallery.py libero OUT_DIR        (in the LIBERO venv)

Run through scripts/shift-gallery.sh, which picks the venvs. The components are written as the
Rust side passes them to `reset` (kind, variant, severity or None), the same recipes as
`storm eval --shifts ...` plays.
"""

import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))

SIZE = 112
SEED = 11

# (file stem, [components per frame]); the ID frame is prepended to every strip.
STRIPS = [
    ("camera-pose", [[("camera", "pose", s)] for s in (2, 5, 10, 20)]),
    ("noise-gaussian", [[("noise", "gaussian", s)] for s in (1, 3, 5)]),
    ("noise-saltpepper", [[("noise", "saltpepper", s)] for s in (1, 3, 5)]),
    ("noise-blur", [[("noise", "blur", s)] for s in (1, 3, 5)]),
    ("noise-jpeg", [[("noise", "jpeg", s)] for s in (1, 3, 5)]),
    ("lighting", [[("lighting", v, None)] for v in ("dark", "bright", "coloured", "side")]),
    ("lighting-dark", [[("lighting", "dark", s)] for s in (1, 3, 5)]),
    ("lighting-bright", [[("lighting", "bright", s)] for s in (1, 3, 5)]),
    ("lighting-coloured", [[("lighting", "coloured", s)] for s in (1, 3, 5)]),
    ("lighting-side", [[("lighting", "side", s)] for s in (1, 3, 5)]),
    ("texture", [[("texture", "", None)]]),
    ("distractors", [[("distractors", v, None)] for v in ("easy", "medium", "hard")]),
    ("objects", [[("objects", v, None)] for v in ("easy", "medium", "hard")]),
    ("robot-joints", [[("robot", "joints", s)] for s in (1, 3, 5)]),
    ("layout-range", [[("layout", "range", s)] for s in (1, 3, 5)]),
    ("composed", [[("camera", "pose", 2), ("noise", "gaussian", 1)]]),
]


def make_env(sim):
    if sim == "metaworld":
        from storm_envs.metaworld_env import MetaWorldEnv

        settings = {"shadows": False, "msaa_samples": 0, "reflection": False, "skybox": False}
        env = MetaWorldEnv("pick-place-v3", ["corner4"], SIZE, SIZE, settings)
        how = env.orientations[0]
    else:
        from storm_envs.libero_env import LiberoEnv

        env = LiberoEnv("libero_10", "0", ["agentview"], SIZE, SIZE, 5, 50)
        how = "flip-rows"
    return env, how


def main():
    sim, out = sys.argv[1], sys.argv[2]
    from storm_envs import render

    os.makedirs(out, exist_ok=True)
    env, how = make_env(sim)
    upright = lambda img: render.oriented(img, how)  # noqa: E731
    id_frame = upright(env.reset(SEED, [])[0][0])
    for stem, frames in STRIPS:
        if sim == "libero" and stem == "layout-range":
            continue  # LIBERO plays fixed init states: no range to go beyond
        row = [id_frame]
        for comps in frames:
            row.append(upright(env.reset(SEED, comps)[0][0]))
        strip = Image.fromarray(np.concatenate(row, axis=1))
        path = os.path.join(out, f"{sim}-{stem}.png")
        strip.quantize(colors=192, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
        print(path, os.path.getsize(path))
    env.close()


if __name__ == "__main__":
    main()
