"""`storm doctor`: versions of the simulator stack and a real headless render."""

import os
import sys
import time


def report():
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

    for mod in ("numpy", "mujoco", "gymnasium", "metaworld", "spacy"):
        lines.append(f"{mod:<11} {version(mod)}")
    try:
        from storm_envs import nouns

        lines.append(f"spacy model {nouns.pipeline_name()}")
    except Exception as e:
        ok = False
        lines.append(f"spacy model MISSING: {e}")
    lines.append(f"MUJOCO_GL   {os.environ.get('MUJOCO_GL', '(unset)')}, PYOPENGL_PLATFORM {os.environ.get('PYOPENGL_PLATFORM', '(unset)')}")
    try:
        import numpy as np
        from OpenGL import GL

        from storm_envs import metaworld_env

        t = time.perf_counter()
        env = metaworld_env.MetaWorldEnv(
            "reach-v3", ["corner2"], 64, 64, dict(shadows=False, msaa_samples=0, reflection=False, skybox=False)
        )
        frames, _, _ = env.reset(0)
        renderer = GL.glGetString(GL.GL_RENDERER).decode()
        env.close()
        img = frames[0]
        if img.shape != (64, 64, 3) or int(img.max()) == int(img.min()):
            raise RuntimeError(f"blank or malformed frame {img.shape}, values {img.min()}..{img.max()}")
        lines.append(f"render      ok: reach-v3 corner2 64x64 in {time.perf_counter() - t:.2f}s, GL_RENDERER {renderer}, mean {float(np.mean(img)):.1f}")
    except Exception as e:
        ok = False
        lines.append(f"render      FAILED: {type(e).__name__}: {e}")
    try:
        diff = pristine_difference()
        if diff != 0:
            ok = False
        lines.append(f"id scene    {'identical to' if diff == 0 else 'DIFFERS from'} MetaWorld's own model (max |diff| {diff})")
    except Exception as e:
        ok = False
        lines.append(f"id scene    FAILED: {type(e).__name__}: {e}")
    return ok, "\n".join(lines)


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
    frames, _, _ = ours.reset(seed)
    ours.close()
    return int(np.abs(plain.astype(int) - frames[0].astype(int)).max())
