#!/usr/bin/env bash
# The live cross-check of storm's LeRobot v3 reader and writer against lerobot 0.4.4 itself.
#
#   bash scripts/check-lerobot.sh
#
# 1. sets up ./.venv-lerobot (scripts/setup-lerobot.sh: lerobot's pins pull torch with its CUDA
#    libraries, about 8 GB, which is why CI runs tests/lerobot.rs on the committed fixtures instead);
# 2. has lerobot write fresh datasets (AV1 and H.264; scripts/lerobot-fixtures.py) and dump what its
#    `LeRobotDataset.__getitem__` returns, then runs tests/lerobot.rs on them: storm must read the
#    same frames, actions, states and tasks;
# 3. in the same run, tests/lerobot.rs exports storm episodes and has lerobot's `LeRobotDataset` load
#    them (STORM_REQUIRE_LEROBOT=1: a missing venv fails instead of skipping).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-lerobot.sh
fresh="$(mktemp -d)"
trap 'rm -rf "$fresh"' EXIT
./.venv-lerobot/bin/python scripts/lerobot-fixtures.py "$fresh"
STORM_LEROBOT_FIXTURES="$fresh" STORM_REQUIRE_LEROBOT=1 cargo test --locked --test lerobot -- --nocapture
