"""Compare storm_envs' torch-free reader of LIBERO init-state files with torch.load, file by file.

    python scripts/check-libero-init-states.py INIT_FILES_DIR

Run it with a Python that has torch and numpy (the LIBERO venv deliberately has no torch);
INIT_FILES_DIR is `<LIBERO venv site-packages>/libero/libero/init_files`. Prints one line per
suite and exits non-zero at the first file whose arrays differ in shape, dtype or any value.
"""

import glob
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
from storm_envs.libero_env import load_init_states  # noqa: E402


def main(root):
    total = 0
    for suite in sorted(os.listdir(root)):
        files = sorted(glob.glob(os.path.join(root, suite, "*.pruned_init")))
        for f in files:
            ours = load_init_states(f)
            theirs = torch.load(f, weights_only=False)
            theirs = np.asarray(theirs)
            if ours.shape != theirs.shape or ours.dtype != theirs.dtype or not np.array_equal(ours, theirs):
                sys.exit(f"{f}: differs (ours {ours.shape} {ours.dtype}, torch {theirs.shape} {theirs.dtype})")
        total += len(files)
        print(f"{suite}: {len(files)} files identical to torch.load")
    if total == 0:
        sys.exit(f"{root}: no .pruned_init files")
    print(f"all {total} files identical (torch {torch.__version__})")


if __name__ == "__main__":
    main(sys.argv[1])
