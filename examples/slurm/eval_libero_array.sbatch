#!/bin/bash
# The paper's LIBERO protocol (4 suites x 10 tasks x 50 init states = 2000 episodes) as one SLURM
# job array: each suite's work list split into SHARDS shards (`pointact eval --shard I/N`), one
# array task per (suite, shard); array task 0 also queues the merge (`pointact eval --merge`),
# which starts once every array task has finished.
#
#   sbatch examples/slurm/eval_libero_array.sbatch OUT CKPT_SPATIAL CKPT_OBJECT CKPT_GOAL CKPT_10
#   sbatch examples/slurm/eval_libero_array.sbatch OUT CKPT        # one checkpoint for every suite
#   # e.g. OUT = outputs/eval_libero, CKPT_SPATIAL = outputs/libero_spatial_pointact/checkpoints/last
#
# OUT/libero_<suite>/shard-I-of-N/ holds each shard's episodes.jsonl, results.json and videos;
# OUT/libero_<suite>/results.json and success.png are the merged results of the suite.
# A shard that stopped (time limit, preemption) resumes from its episodes.jsonl: resubmit only
# its array ids (sbatch --array=5,17 ...), then merge by hand:
#   for s in spatial object goal 10; do pointact eval --merge OUT/libero_$s; done
#
# Environment: SHARDS (default 10; the array is 0-(4*SHARDS-1), so pass --array to sbatch when it
# changes), SUITES (default "spatial object goal 10"), DEVICE (default cuda), EVAL_ARGS (more
# `pointact eval` options, e.g. "--workers 4").
#SBATCH --job-name=pointact-eval-libero
#SBATCH --array=0-39
#SBATCH --gpus=1
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --output=slurm-%x-%A_%a.out
set -euo pipefail

usage="usage: sbatch eval_libero_array.sbatch OUT CHECKPOINT_PER_SUITE... (or one CHECKPOINT for all)"
OUT=${1:?$usage}
shift
read -r -a suites <<< "${SUITES:-spatial object goal 10}"
if (( $# != 1 && $# != ${#suites[@]} )); then
  echo "$usage: got $# checkpoints for ${#suites[@]} suites (${suites[*]})" >&2
  exit 2
fi
checkpoints=("$@")
shards=${SHARDS:-10}
id=${SLURM_ARRAY_TASK_ID:?run as a SLURM job array (sbatch --array=0-$((${#suites[@]} * shards - 1)))}
if (( id >= ${#suites[@]} * shards )); then
  echo "array task $id: only ${#suites[@]} suites x $shards shards (ids 0-$((${#suites[@]} * shards - 1)))" >&2
  exit 2
fi
suite=${suites[id / shards]}
shard=$((id % shards))
ckpt=${checkpoints[$(( $# == 1 ? 0 : id / shards ))]}

if (( id == 0 )) && [[ -n "${SLURM_ARRAY_JOB_ID:-}" ]] && command -v sbatch > /dev/null; then
  merge=""
  for s in "${suites[@]}"; do merge+="pointact eval --merge '$OUT/libero_$s' && "; done
  sbatch --dependency="afterok:$SLURM_ARRAY_JOB_ID" --job-name=pointact-eval-libero-merge \
    --output="slurm-%x-%j.out" --wrap "${merge}true"
fi

# --tasks libero_10, not 10 (a task index); --shard I/N explicit: the array index also picks the suite
# shellcheck disable=SC2086  # EVAL_ARGS is a list of options
pointact eval "$ckpt" --env libero --tasks "libero_$suite" --shard "$shard/$shards" --out "$OUT/libero_$suite" \
  --device "${DEVICE:-cuda}" --no-progress ${EVAL_ARGS:-}
