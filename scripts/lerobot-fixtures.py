"""Make tests/fixtures/lerobot-*: LeRobot v3 datasets written by lerobot itself, and what lerobot's
own reader returns for every frame, for tests/lerobot.rs to compare storm's reader with.

    .venv-lerobot/bin/python scripts/lerobot-fixtures.py tests/fixtures

(the venv: scripts/setup-lerobot.sh). Each fixture folder holds the dataset (`meta/`, `data/`,
`videos/`) and `expected.safetensors`: for every frame i of the dataset, in `LeRobotDataset`
order, `ds[i]`'s images as u8 (N, H, W, 3) (lerobot returns float CHW in [0, 1]: `x * 255` rounds
back exactly), `action`, `observation.state`, `episode_index`, `frame_index`, `timestamp`,
`task_index`, and the task strings (`task` per frame) in the header metadata as JSON.

The datasets are small (three episodes of a few frames at 64x64) and deterministic in content
(a square moving over a gradient); the encoders' output is what this lerobot writes.
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot.datasets.lerobot_dataset import LeRobotDataset

H, W = 64, 64
FPS = 10
LENGTHS = [6, 8, 5]
TASKS = ["push the block to the left", "open the drawer", "push the block to the left"]


def frame_image(ep, t, phase):
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack(
        [(x * 4 + phase) % 256, (y * 4 + ep * 40) % 256, ((x + y) * 2 + t * 9) % 256], axis=-1
    ).astype(np.uint8)
    s = 8 + 5 * t
    img[(s % (H - 12)) : (s % (H - 12)) + 12, 10 + ep * 12 : 22 + ep * 12] = [250, 30 * ep, 20]
    return img


def make(root: Path, vcodec: str, image_camera: bool):
    if root.exists():
        shutil.rmtree(root)
    features = {
        "observation.images.front": {
            "dtype": "video",
            "shape": (H, W, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "action": {"dtype": "float32", "shape": (3,), "names": ["dx", "dy", "dz"]},
    }
    if image_camera:
        features["observation.images.wrist"] = {
            "dtype": "image",
            "shape": (H, W, 3),
            "names": ["height", "width", "channels"],
        }
    ds = LeRobotDataset.create(
        f"storm/{root.name}",
        fps=FPS,
        features=features,
        root=root,
        robot_type="fixture_arm",
        use_videos=True,
        vcodec=vcodec,
    )
    rng = np.random.default_rng(0)
    for ep, (n, task) in enumerate(zip(LENGTHS, TASKS)):
        for t in range(n):
            frame = {
                "observation.images.front": frame_image(ep, t, 0),
                "observation.state": rng.standard_normal(4).astype(np.float32),
                "action": rng.standard_normal(3).astype(np.float32),
                "task": task,
            }
            if image_camera:
                frame["observation.images.wrist"] = frame_image(ep, t, 128)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    dump_expected(root)


def dump_expected(root: Path):
    ds = LeRobotDataset(f"storm/{root.name}", root=root, video_backend="pyav")
    items = [ds[i] for i in range(len(ds))]
    out = {}
    for key in ds.meta.camera_keys:
        x = torch.stack([it[key] for it in items])  # (N, 3, H, W) float in [0, 1]
        out[key] = (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    for key in ["action", "observation.state", "timestamp"]:
        out[key] = torch.stack([it[key] for it in items]).to(torch.float32).contiguous()
    for key in ["episode_index", "frame_index", "task_index", "index"]:
        out[key] = torch.stack([it[key] for it in items]).to(torch.int64).contiguous()
    tasks = [it["task"] for it in items]
    save_file(out, str(root / "expected.safetensors"), metadata={"task": json.dumps(tasks)})


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures")
    make(out / "lerobot-av1", "libsvtav1", image_camera=True)
    make(out / "lerobot-h264", "h264", image_camera=False)


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--expected":
        dump_expected(Path(sys.argv[2]))
    else:
        main()
