#!/usr/bin/env bash
# The venv of the PyTorch reference benchmarks (benches/torch_*.py), to compare `storm bench` with
# PyTorch side by side on the same machine and threads (docs/performance.md).
#
#   scripts/setup-torch.sh [VENV_DIR]        default: ./.venv-torch
#
# Nothing in storm needs it at run or test time. Large: the PyPI torch wheel pulls its CUDA
# libraries too (about 5 GB installed), even on a CPU-only machine.
# Idempotent like the other setup scripts: a stamp records the pins; when it matches, it only checks.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$here/.venv-torch}"
python="${PYTHON:-python3}"

# The versions the PyTorch numbers in docs/performance.md were measured with.
pins=(
  "torch==2.15.0"
  "numpy==2.4.6"
  "transformers==5.27.1"
)
stamp_text="$(printf '%s\n' "${pins[@]}")"

check() {
  "$venv/bin/python" -c 'import torch, numpy, transformers'
}

log() { echo "$(basename "$0" .sh): $*" >&2; }
if [[ -f "$venv/.storm-setup" ]] && [[ "$(cat "$venv/.storm-setup")" == "$stamp_text" ]] && check 2>/dev/null; then
  log "up to date: $venv"
  exit 0
fi
if [[ ! -x "$venv/bin/python" ]]; then
  log "creating $venv"
  "$python" -m venv "$venv"
fi
log "installing ${pins[*]}"
"$venv/bin/python" -m pip install -q --disable-pip-version-check "${pins[@]}"
check
printf '%s' "$stamp_text" >"$venv/.storm-setup"
log "done: $venv"
