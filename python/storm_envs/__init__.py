"""Python side of storm's simulator bridge.

The `storm` binary embeds CPython (pyo3) and loads these modules from sources compiled into it,
so the binary and this package always match. Each module is usable from plain Python too, which
is how `scripts/bench-bridge.py` measures the bridge's overhead:

    PYTHONPATH=python .venv/bin/python -c "import storm_envs.doctor as d; print(d.report())"

Modules: render (offscreen MuJoCo rendering with a recorded recipe), metaworld_env (one MetaWorld
v3 task with real seeding and the scripted expert), shifts (run-time OOD scenes), nouns (spaCy),
doctor (versions and a headless-render probe).
"""

PROTOCOL = 1  # bumped when the Rust <-> Python call signatures change
