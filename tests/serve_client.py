"""openpi's own websocket client (openpi-client 0.1.2, unmodified) against `storm serve`.

    python tests/serve_client.py replay --port P --episode DIR --out FILE [--api-key K]
        Plays back an episode that storm recorded in process (DIR/episode.json and raw arrays,
        written by tests/serve.rs) through the server the way a robot client runs a chunked
        policy: one message per chunk carrying the frames since the previous message, the
        reply's actions executed in order. Writes the served actions as raw float32 (steps, A)
        to FILE and the reply of every message to FILE.json.

    python tests/serve_client.py lerobot --port P --episode DIR --out FILE [--api-key K]
        The same episode through python/storm_serve_lerobot.py, a step at a time, the frames
        given in LeRobot's dataset layout (`observation.state`, `observation.environment_state`,
        `observation.images.<camera>` as C×H×W floats in [0, 1]).

    python tests/serve_client.py bench --port P --messages N --clients C [--frames T]
        Round-trip time per chunk, C clients at once, random images at the policy's frame size;
        prints one JSON line.

Run with the venv of scripts/setup-serve.sh.
"""

import argparse
import json
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy


def replay(args):
    meta = json.load(open(f"{args.episode}/episode.json"))
    steps, (h, w), p = meta["steps"], meta["image_hw"], meta["proprio_dim"]
    images = np.fromfile(f"{args.episode}/images.u8", np.uint8).reshape(steps, h, w, 3)
    proprio = np.fromfile(f"{args.episode}/proprio.f32", np.float32).reshape(steps, p)
    env_state = np.fromfile(f"{args.episode}/env_state.f64", np.float64).reshape(steps, -1)
    client = websocket_client_policy.WebsocketClientPolicy(
        host="127.0.0.1", port=args.port, api_key=args.api_key
    )
    server = client.get_server_metadata()
    assert server["server"] == "storm", server
    camera = server["camera"]
    actions, replies = [], []
    # The first message is step 0; each next one carries the frames of the steps the previous
    # chunk was executed in, the last being the step the new chunk starts at.
    last, t = -1, 0
    while t < steps:
        frames = slice(last + 1, t + 1)
        obs = {
            "observation/state": proprio[frames],
            "observation/environment_state": env_state[frames],
            "prompt": meta["prompt"],
        }
        if camera is not None:
            obs[f"observation/images/{camera}"] = images[frames]
        if t == 0:
            obs["reset"] = True
            obs["seed"] = meta["seed"]
        out = client.infer(obs)
        chunk = out["actions"]
        assert chunk.dtype == np.float32 and chunk.ndim == 2, (chunk.dtype, chunk.shape)
        replies.append({"step": t, "rows": int(chunk.shape[0]), "server_timing": out["server_timing"]})
        actions.append(chunk)
        last, t = t, t + chunk.shape[0]
    served = np.concatenate(actions)[:steps]
    served.astype("<f4").tofile(args.out)
    json.dump({"metadata": server, "replies": replies}, open(f"{args.out}.json", "w"))


def lerobot(args):
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
    from storm_serve_lerobot import StormServePolicy

    meta = json.load(open(f"{args.episode}/episode.json"))
    steps, (h, w), p = meta["steps"], meta["image_hw"], meta["proprio_dim"]
    images = np.fromfile(f"{args.episode}/images.u8", np.uint8).reshape(steps, h, w, 3)
    proprio = np.fromfile(f"{args.episode}/proprio.f32", np.float32).reshape(steps, p)
    env_state = np.fromfile(f"{args.episode}/env_state.f64", np.float64).reshape(steps, -1)
    policy = StormServePolicy("127.0.0.1", args.port, prompt=meta["prompt"], api_key=args.api_key)
    policy.reset(seed=meta["seed"])
    camera = policy.camera
    actions = []
    for t in range(steps):
        obs = {"observation.state": proprio[t], "observation.environment_state": env_state[t]}
        if camera is not None:
            obs[f"observation.images.{camera}"] = np.transpose(images[t], (2, 0, 1)).astype(np.float32) / 255.0
        actions.append(policy.select_action(obs))
    np.stack(actions).astype("<f4").tofile(args.out)


def bench(args):
    results, errors = [], []
    start = threading.Barrier(args.clients + 1)

    def client_loop(k):
        try:
            client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=args.port)
            meta = client.get_server_metadata()
            rng = np.random.default_rng(k)
            h, w = meta["image_hw"]
            t_frames = args.frames
            obs = {
                f"observation/images/{meta['camera']}": rng.integers(
                    0, 256, (t_frames, h, w, 3), dtype=np.uint8
                ),
                "observation/state": rng.standard_normal((t_frames, meta["proprio_dim"])).astype(
                    np.float32
                ),
                "prompt": meta["instructions"][meta["tasks"][0]],
            }
            client.infer({**obs, "reset": True, "seed": k})
            rtt, infer = [], []
            start.wait()
            for _ in range(args.messages):
                t0 = time.perf_counter()
                out = client.infer(obs)
                rtt.append((time.perf_counter() - t0) * 1e3)
                infer.append(out["server_timing"]["infer_ms"])
            results.append((rtt, infer))
        except Exception as e:  # reported below; the barrier must not hang
            errors.append(repr(e))
            start.abort()

    threads = [threading.Thread(target=client_loop, args=(k,)) for k in range(args.clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise SystemExit("; ".join(errors))
    rtt = np.concatenate([r for r, _ in results])
    infer = np.concatenate([i for _, i in results])
    overhead = rtt - infer
    print(
        json.dumps(
            {
                "clients": args.clients,
                "messages": int(rtt.size),
                "frames_per_message": args.frames,
                "rtt_ms_median": float(np.median(rtt)),
                "infer_ms_median": float(np.median(infer)),
                "overhead_ms_median": float(np.median(overhead)),
                "overhead_ms_p90": float(np.percentile(overhead, 90)),
                "chunks_per_s": float(rtt.size / wall),
            }
        )
    )


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("replay")
    r.add_argument("--port", type=int, required=True)
    r.add_argument("--episode", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--api-key")
    lr = sub.add_parser("lerobot")
    lr.add_argument("--port", type=int, required=True)
    lr.add_argument("--episode", required=True)
    lr.add_argument("--out", required=True)
    lr.add_argument("--api-key")
    b = sub.add_parser("bench")
    b.add_argument("--port", type=int, required=True)
    b.add_argument("--messages", type=int, default=200)
    b.add_argument("--clients", type=int, default=1)
    b.add_argument("--frames", type=int, default=1)
    args = ap.parse_args()
    {"replay": replay, "lerobot": lerobot, "bench": bench}[args.mode](args)


if __name__ == "__main__":
    main()
