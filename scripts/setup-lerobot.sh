#!/usr/bin/env bash
# The venv of the LeRobot cross-check (tests/lerobot.rs, scripts/lerobot-fixtures.py): lerobot's own
# `LeRobotDataset` writes the datasets storm reads and loads the datasets storm writes.
#
#   scripts/setup-lerobot.sh [VENV_DIR]        default: ./.venv-lerobot
#
# Nothing in storm needs it at run time. Large: lerobot pins torch<2.11, and PyPI's torch wheel pulls
# its CUDA libraries too (about 5 GB installed), so CI does not set it up: its tests run on fixtures
# that this venv made (tests/fixtures/lerobot-*), and the live cross-check runs where the venv exists.
# Idempotent like the other setup scripts: a stamp records the pins; when it matches, it only checks.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$here/.venv-lerobot}"
python="${PYTHON:-python3}"

# lerobot 0.4.4 is the newest release that installs on Python 3.11; its own pins choose torch, av
# (PyAV, FFmpeg bundled: the `pyav` video backend) and datasets.
pins=(
  "lerobot==0.4.4"
)
stamp_text="$(printf '%s\n' "${pins[@]}")"

check() {
  "$venv/bin/python" -c 'import lerobot.datasets.lerobot_dataset, av'
}

# shellcheck source=setup-common.sh
source "$here/scripts/setup-common.sh"
exit_if_up_to_date
ensure_venv
log "installing ${pins[*]}"
pip_install "${pins[@]}"
check
mark_done
