#!/usr/bin/env bash
# A full paper-protocol evaluation as a Slurm job array: every array task plays one shard of the
# (task, shift, episode) grid into its own folder, and `storm report` merges them afterwards.
# `--shard I/N` is deterministic (grid item j belongs to shard j mod N), so a failed or pre-empted
# array task is simply resubmitted: it resumes its own folder and skips the finished episodes.
#
#   sbatch --array=0-15 scripts/eval-slurm.sh POLICY SUITE OUT_ROOT [extra storm eval flags]
#   # when all array tasks are done:
#   storm report OUT_ROOT/shard-* --out OUT_ROOT/report.md --json OUT_ROOT/report.json
#
# e.g. sbatch --array=0-15 scripts/eval-slurm.sh runs/policy-storm metaworld10 evals/storm --name storm
#
# Each array task runs `--workers` simulator processes on its own CPUs (--cpus-per-task); rendering
# is CPU-bound (llvmpipe) unless the nodes have EGL on a GPU. LIBERO needs its venv:
# add `--python-venv .venv-libero` to STORM_GLOBAL.
#SBATCH --job-name=storm-eval
#SBATCH --cpus-per-task=4
#SBATCH --time=04:00:00
#SBATCH --output=slurm-%A_%a.out
set -euo pipefail

policy="${1:?policy (expert|zero|random or a policy folder)}"
suite="${2:?suite (metaworld10, libero90, ... or a TOML file)}"
root="${3:?output root}"
shift 3
count="${SLURM_ARRAY_TASK_COUNT:?run as a job array (sbatch --array=0-N)}"
index="${SLURM_ARRAY_TASK_ID:?}"
# Array ids must be 0..count-1 for the shards to cover the grid.
min="${SLURM_ARRAY_TASK_MIN:-0}"
index=$((index - min))
storm="${STORM:-storm}"
# shellcheck disable=SC2086
"$storm" ${STORM_GLOBAL:-} eval --policy "$policy" --suite "$suite" \
  --shard "$index/$count" --workers "${SLURM_CPUS_PER_TASK:-1}" \
  --out "$root/shard-$index" "$@"
