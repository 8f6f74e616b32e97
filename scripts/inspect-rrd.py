"""Summarise a rerun recording: application id and rows per entity.

    pip install rerun-sdk==0.36.3 && python scripts/inspect-rrd.py RUN/viz.rrd

How the check of `storm pretrain --rerun` in docs/stage1.md was made (rerun's own reader, not ours).
"""

import sys
from collections import Counter

from rerun.experimental import RrdReader


def main(path):
    reader = RrdReader(path)
    recordings = reader.recordings()
    if not recordings:
        sys.exit(f"{path}: no recording in this file")
    rows = Counter()
    for chunk in reader.stream():
        rows[str(chunk.entity_path)] += chunk.num_rows
    print(f"{path}: application {recordings[0].application_id}")
    for entity, n in sorted(rows.items()):
        print(f"  {entity}: {n} rows")


if __name__ == "__main__":
    main(sys.argv[1])
