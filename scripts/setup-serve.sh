#!/usr/bin/env bash
# The venv of the `storm serve` tests (tests/serve.rs): openpi's own websocket client, unmodified,
# from PyPI, to drive the server the way openpi's robot clients do.
#
#   scripts/setup-serve.sh [VENV_DIR]       default: ./.venv-serve
#
# Separate from ./.venv (the simulators' venv, embedded by `storm`): the server needs no Python,
# only the test's client does, and openpi-client pins numpy < 2.
# Idempotent like setup-onnx.sh: a stamp records the pins; when it matches, it only checks.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$here/.venv-serve}"
python="${PYTHON:-python3}"

# openpi-client 0.1.2 and the versions of its dependencies the tests were run with.
pins=(
  "openpi-client==0.1.2"
  "numpy==1.26.4"
  "msgpack==1.2.4"
  "websockets==17.4"
  "dm-tree==0.1.10"
  "pillow==13.0.0"
  "typing-extensions==4.16.0"
  "absl-py==2.5.1"
  "attrs==26.1.0"
  "wrapt==2.5.2"
)
stamp_text="$(printf '%s\n' "${pins[@]}")"

check() {
  "$venv/bin/python" -c 'import openpi_client.websocket_client_policy, numpy'
}

# shellcheck source=setup-common.sh
source "$here/scripts/setup-common.sh"
exit_if_up_to_date
ensure_venv
log "installing ${pins[*]}"
pip_install "${pins[@]}"
check
mark_done
