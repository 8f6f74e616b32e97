#!/usr/bin/env bash
# storm against PyTorch on this machine, in one sitting
# (docs/performance.md#storm-against-pytorch-f32: the quiet-machine
# tables): for each storm binary given (default target/release/storm), the stage-1 step at two
# sizes, the DINOv2 backbones and the closed loop, then the same in PyTorch eager f32 from
# ./.venv-torch (scripts/setup-torch.sh). The load average is printed between the blocks: the
# ratios mean something only while it stays low.
#
#   bash scripts/bench-vs-torch.sh [STORM_BINARY ...]
#   bash scripts/bench-vs-torch.sh target/release/storm /tmp/storm-mkl    # main and mkl builds
set -euo pipefail
cd "$(dirname "$0")/.."
export CANDLE_NUM_THREADS=${CANDLE_NUM_THREADS:-1}
THREADS=${THREADS:-2}
py=.venv-torch/bin/python
[[ -x "$py" ]] || { echo "bench-vs-torch: no $py (run scripts/setup-torch.sh)" >&2; exit 1; }
bins=("$@")
[[ ${#bins[@]} -gt 0 ]] || bins=(target/release/storm)
uptime
for S in "${bins[@]}"; do
  echo "=== $S"
  "$S" --threads "$THREADS" bench pretrain-step --batch 8 --patches 64 --feat 384 --dec-hidden 512 --iters 10
  "$S" --threads "$THREADS" bench pretrain-step --batch 16 --patches 256 --feat 768 --dec-hidden 2048 --iters 1
  "$S" --threads "$THREADS" bench backbone --batch 1,8 --iters 2 --models dinov2-small,dinov2-base
  "$S" --threads "$THREADS" bench closed-loop --models dinov2-small,dinov2-base --iters 3
  uptime
done
echo "=== PyTorch"
"$py" benches/torch_storm_step.py --batch 8 --patches 64 --feat 384 --dec-hidden 512 --steps 10 --threads "$THREADS"
"$py" benches/torch_storm_step.py --batch 16 --patches 256 --feat 768 --dec-hidden 2048 --steps 1 --threads "$THREADS"
"$py" benches/torch_backbone.py --models small,base --batch 1,8 --iters 2 --threads "$THREADS"
"$py" benches/torch_closed_loop.py --models small,base --iters 3 --threads "$THREADS"
uptime
