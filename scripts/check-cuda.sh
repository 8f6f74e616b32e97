#!/usr/bin/env bash
# Type-check the `cuda` build (`cargo check --features cuda`) on a machine without a GPU or a
# CUDA install: nvcc comes from PyPI (the nvidia-cuda-nvcc wheel) in a small venv, which is all
# candle's kernel build needs to compile its .cu files to PTX; only linking a binary would need
# the CUDA runtime libraries, and `check` does not link. What this proves is that storm and
# candle's CUDA backend compile together; CUDA parity and speed need a GPU
# (docs/performance.md#cuda).
#
#   scripts/check-cuda.sh [VENV_DIR]        default: ./.venv-cuda
#
# Its own target dir (target/check-cuda) so that the feature switch does not invalidate the
# normal builds.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$here/.venv-cuda}"
python="${PYTHON:-python3}"
# nvcc, and CCCL for the <nv/target> header that cuda_fp16.h includes (not in the nvcc wheel).
pin="nvidia-cuda-nvcc==13.5.37 nvidia-cuda-cccl==13.3.5.0.6"
log() { echo "$(basename "$0" .sh): $*" >&2; }

if [[ "$(cat "$venv/.storm-setup" 2>/dev/null)" != "$pin" ]]; then
  [[ -x "$venv/bin/python" ]] || "$python" -m venv "$venv"
  log "installing $pin"
  # shellcheck disable=SC2086
  "$venv/bin/python" -m pip install -q --disable-pip-version-check $pin
  printf '%s' "$pin" >"$venv/.storm-setup"
fi
cuda_root="$("$venv/bin/python" -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')"
if [[ ! -x "$cuda_root/bin/nvcc" ]]; then
  log "no nvcc at $cuda_root/bin/nvcc: the $pin wheel's layout changed"
  exit 1
fi
export PATH="$cuda_root/bin:$PATH"
export CUDA_ROOT="$cuda_root" CUDA_PATH="$cuda_root"
# cudarc 0.19 knows CUDA versions up to 13.4; the wheel is 13.5, whose API it uses unchanged.
export CUDARC_CUDA_VERSION=13040
# No GPU to ask: compile candle's kernels for sm_90 (H100), the compute capability we target.
export CUDA_COMPUTE_CAP=90
log "nvcc $("$cuda_root/bin/nvcc" --version | tail -1)"
cd "$here"
cargo check --locked --features cuda --all-targets --target-dir target/check-cuda "$@"
