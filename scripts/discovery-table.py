#!/usr/bin/env python3
"""Merge `storm discover --dataset episodes` JSON files into one Markdown table, with a 95%
interval per metric from a bootstrap over episodes (frames of one episode are not independent, so
episodes, not frames, are resampled; 2000 resamples, seed 0). Standard library only.

    python3 scripts/discovery-table.py SET=NAME=FILE.json ...
"""
import json
import random
import sys
from collections import OrderedDict


def episode_of(image_id):
    # `task/ep<slot>/t<frame>`
    return image_id.rsplit("/", 1)[0]


def mean(v):
    return sum(v) / len(v) if v else float("nan")


def boot(values, ids, rng, n=2000):
    groups = OrderedDict()
    for v, i in zip(values, ids):
        if v is not None:
            groups.setdefault(episode_of(i), []).append(v)
    keys = list(groups)
    point = mean([v for k in keys for v in groups[k]])
    stats = []
    for _ in range(n):
        pick = [rng.choice(keys) for _ in keys]
        stats.append(mean([v for k in pick for v in groups[k]]))
    stats.sort()
    return point, stats[int(0.025 * n)], stats[int(0.975 * n) - 1], len(keys)


def pct(x):
    return f"{100 * x:.1f}"


def main(args):
    rng = random.Random(0)
    rows = []
    for a in args:
        sset, name, path = a.split("=", 2)
        j = json.load(open(path))
        per = j["per_image"]
        cells = []
        for key in ("fg_ari", "mbo_instance"):
            p, lo, hi, n_ep = boot(per[key], per["image_id"], rng)
            cells.append(f"{pct(p)} [{pct(lo)}, {pct(hi)}]")
        for key, cnt in (("binding_hits", "conditioned_slots"), ("robot_arm_binding_hits", None)):
            v = j.get(key)
            cells.append("–" if v is None else pct(v))
        rows.append((sset, name, j["episodes"]["frames"], n_ep, cells))
    print("| held-out set | method | frames (episodes) | FG-ARI [95% CI] | mBO^i [95% CI] | binding hits | \"robot arm\" hits |")
    print("|---|---|---|---|---|---|---|")
    for sset, name, frames, n_ep, cells in rows:
        print(f"| {sset} | {name} | {frames} ({n_ep}) | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
