"""`storm doctor`: versions of the simulator stack and a real headless render."""

import os
import sys
import time


def _installed(mod):
    import importlib.util

    return importlib.util.find_spec(mod) is not None


def report():
    """(ok, text). A venv may hold the MetaWorld stack (scripts/setup-python.sh), the LIBERO
    stack (scripts/setup-libero.sh) or both; every stack present must be complete and render."""
    lines = [
        f"python      {sys.version.split()[0]} ({sys.executable}; prefix {sys.prefix})",
    ]
    ok = True

    def version(mod):
        nonlocal ok
        try:
            m = __import__(mod)
            from importlib.metadata import version as dist_version

            v = getattr(m, "__version__", None) or dist_version(mod)
            return f"{v} ({os.path.dirname(m.__file__)})"
        except Exception as e:  # report every missing piece, not just the first
            ok = False
            return f"MISSING: {type(e).__name__}: {e}"

    def check(label, fn):
        nonlocal ok
        try:
            lines.append(f"{label:<11} {fn()}")
        except Exception as e:
            ok = False
            lines.append(f"{label:<11} FAILED: {type(e).__name__}: {e}")

    stacks = [name for name, mod in (("metaworld", "metaworld"), ("libero", "libero")) if _installed(mod)]
    if not stacks:
        ok = False
        lines.append("simulators MISSING: neither metaworld nor libero is installed in this venv")
    else:
        lines.append(f"simulators  {', '.join(stacks)}")
    for mod in ("numpy", "mujoco", "spacy"):
        lines.append(f"{mod:<11} {version(mod)}")
    try:
        from storm_envs import nouns

        lines.append(f"spacy model {nouns.pipeline_name()}")
    except Exception as e:
        ok = False
        lines.append(f"spacy model MISSING: {e}")
    lines.append(f"MUJOCO_GL   {os.environ.get('MUJOCO_GL', '(unset)')}, PYOPENGL_PLATFORM {os.environ.get('PYOPENGL_PLATFORM', '(unset)')}")
    if "metaworld" in stacks:
        for mod in ("gymnasium", "metaworld"):
            lines.append(f"{mod:<11} {version(mod)}")
        check("render", _metaworld_render)
        check("id scene", _id_scene)
    if "libero" in stacks:
        for mod in ("robosuite", "bddl"):
            lines.append(f"{mod:<11} {version(mod)}")
        check("libero", _libero_files)
        check("render", _libero_render)
    return ok, "\n".join(lines)


def _metaworld_render():
    import numpy as np
    from OpenGL import GL

    from storm_envs import metaworld_env

    t = time.perf_counter()
    env = metaworld_env.MetaWorldEnv(
        "reach-v3", ["corner2"], 64, 64, dict(shadows=False, msaa_samples=0, reflection=False, skybox=False)
    )
    frames, _, _, _ = env.reset(0)
    renderer = GL.glGetString(GL.GL_RENDERER).decode()
    env.close()
    img = frames[0]
    if img.shape != (64, 64, 3) or int(img.max()) == int(img.min()):
        raise RuntimeError(f"blank or malformed frame {img.shape}, values {img.min()}..{img.max()}")
    return f"ok: reach-v3 corner2 64x64 in {time.perf_counter() - t:.2f}s, GL_RENDERER {renderer}, mean {float(np.mean(img)):.1f}"


def _id_scene():
    diff = pristine_difference()
    if diff != 0:
        raise RuntimeError(f"DIFFERS from MetaWorld's own model (max |diff| {diff})")
    return "identical to MetaWorld's own model (max |diff| 0)"


def _libero_files():
    from storm_envs import libero_env

    counts = {s: len(libero_env.suite_tasks(s)) for s in libero_env.SUITES}
    bddl, init = libero_env.task_files("libero_90", libero_env.suite_tasks("libero_90")[0])
    states = libero_env.load_init_states(init)
    assets = os.path.join(os.path.dirname(os.path.dirname(bddl)), "..", "assets")
    if not os.path.isdir(os.path.join(assets, "scenes")):
        raise FileNotFoundError(f"{os.path.normpath(assets)} has no scenes/ (install the asset wheels: scripts/setup-libero.sh)")
    return (f"{version_of('libero')}; suites " + ", ".join(f"{k} {v}" for k, v in counts.items())
            + f"; init states {states.shape[0]}x{states.shape[1]}; config {libero_env._ensure_config()}")


def version_of(dist):
    from importlib.metadata import version as dist_version

    return dist_version(dist)


def _libero_render():
    import numpy as np

    from storm_envs import libero_env

    t = time.perf_counter()
    env = libero_env.LiberoEnv("libero_90", "0", ["agentview"], 64, 64, 0, 1)
    frames, _, _, _ = env.reset(0)
    env.close()
    img = frames[0]
    if img.shape != (64, 64, 3) or int(img.max()) == int(img.min()):
        raise RuntimeError(f"blank or malformed frame {img.shape}, values {img.min()}..{img.max()}")
    return f"ok: libero_90 task 0 agentview 64x64 in {time.perf_counter() - t:.2f}s, mean {float(np.mean(img)):.1f}"


def pristine_difference(task="drawer-open-v3", seed=3, size=64, camera="corner4"):
    """Largest pixel difference between a frame of MetaWorld's unmodified model and the
    bridge's frame of the same in-distribution episode. The bridge recompiles the model with
    render-only additions (shifts.py); hidden, they must change nothing."""
    import pickle

    import metaworld
    import mujoco
    import numpy as np
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from storm_envs import metaworld_env, render

    fast = dict(shadows=False, msaa_samples=0, reflection=False, skybox=False)
    cls = ALL_V3_ENVIRONMENTS[task]
    env = cls()
    env.set_task(metaworld.Task(env_name=task, data=pickle.dumps(
        dict(env_cls=cls, rand_vec=np.zeros(0), partially_observable=False))))
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.seed(seed)
    env.reset()
    mujoco.mj_forward(env.model, env.data)  # as the bridge does after reset (see metaworld_env)
    r = render.Renderer(env.model, size, size, fast)
    plain = r.render(env.data, env.model.camera(camera).id)
    r.close()
    env.close()
    ours = metaworld_env.MetaWorldEnv(task, [camera], size, size, fast)
    frames, _, _, _ = ours.reset(seed)
    ours.close()
    return int(np.abs(plain.astype(int) - frames[0].astype(int)).max())
