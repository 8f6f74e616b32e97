#!/usr/bin/env bash
# Pictures of every shift kind at its severities, from MetaWorld (pick-place-v3, corner4) and
# LIBERO (libero_10 task 0, agentview), 112 px, into docs/img/shifts/ (docs/shifts.md shows them).
#
#   scripts/shift-gallery.sh [OUT_DIR]     default: docs/img/shifts
#
# Needs ./.venv (scripts/setup-python.sh) and ./.venv-libero (scripts/setup-libero.sh), or
# $STORM_VENV / $STORM_LIBERO_VENV; the MetaWorld `objects` strip takes LIBERO's meshes from the
# LIBERO venv. About two minutes on 2 cores.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$here/docs/img/shifts}"
venv="${STORM_VENV:-$here/.venv}"
libero_venv="${STORM_LIBERO_VENV:-$here/.venv-libero}"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
export STORM_LIBERO_VENV="$libero_venv"
export LIBERO_CONFIG_PATH="${LIBERO_CONFIG_PATH:-$libero_venv/libero-config}"
"$venv/bin/python" "$here/scripts/shift-gallery.py" metaworld "$out"
"$libero_venv/bin/python" "$here/scripts/shift-gallery.py" libero "$out"
du -ch "$out"/*.png | tail -1
