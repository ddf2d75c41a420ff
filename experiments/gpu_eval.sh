#!/usr/bin/env bash
# Issue 9's success tables in one GPU command (≤ 10 min): every registered compressor on every task
# over held-out seeds (`eval_success --tasks all --match-rho`: 7 compiles for the tasks together,
# one per task for each baseline at DepthCache's ρ of that task), then the sweeps on pick_place and
# perturb (`sweep_success`) in whatever time is left. Each driver rewrites its files as it goes and
# runs under a timeout, so a slow compile costs points, never the whole run.
#
# The checkpoint: the shipped depthcache_jax/checkpoints/policy_cpu (MODEL=policy_cpu, the default;
# MODEL=policy_small for the larger preset), or a run's .tar in the
# git-ignored .ckpt/ (carry [".whl", ".ckpt"]), passed as the first argument:
#   run(command="bash experiments/gpu_eval.sh .ckpt/policy_cpu.tar <commit>",
#       carry=[".whl", ".ckpt"], timeout_s=600)
# Environment: COMPRESSORS=a,b (default: every registered one), SEEDS (128), SEED (0, the evaluation
# seeds; 7 are the calibration seeds), TABLE_S (the table's timeout, 400 s), TABLE=0 (sweeps alone),
# SWEEPS=none (the table alone), EVAL_ARGS (more eval_success flags, e.g. "--set r_min=0.7").
# Writes under $OUT: results/eval_success_<task>_<gpu>.{json,md} (4 tasks) and the summary table
# results/eval_success_summary_<gpu>.{json,md} (Tables I / III shape),
# results/sweep_success_<gpu>.{json,md} and its plots, all as one results.tar, and gpu_eval.log.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/gpu_eval}
source experiments/gpu_setup.sh gpu_eval
mkdir -p "$OUT/results"

CHECKPOINT=${1:-depthcache_jax/checkpoints/policy_cpu}
export DEPTHCACHE_COMMIT="${2:-unknown}+wt"
if [[ "$CHECKPOINT" == *.tar ]]; then
  mkdir -p /tmp/ckpt && tar -xf "$CHECKPOINT" -C /tmp/ckpt
  CHECKPOINT=/tmp/ckpt/$(tar -tf "$CHECKPOINT" | head -1 | cut -d/ -f1)
fi
say "checkpoint $CHECKPOINT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>&1 | tee -a "$LOG"

ALL=identity,depthcache,depthcache_no_aux,depthcache_no_partition,depthcache_no_progressive
ALL=${COMPRESSORS:-$ALL,depthcache_no_protection,depthcache_no_reinit,fastv,tome_uniform,random,pool2x2}
if [[ "${TABLE:-1}" == 1 ]]; then  # TABLE=0: the sweeps alone
  say "eval_success: every compressor, every task"
  # shellcheck disable=SC2086
  timeout "${TABLE_S:-400}" python3 experiments/eval_success.py --model "${MODEL:-policy_cpu}" --tasks all \
    --seeds "${SEEDS:-128}" --seed "${SEED:-0}" --match-rho --compressors "$ALL" --checkpoint "$CHECKPOINT" \
    --out "$OUT/results" ${EVAL_ARGS:-} 2>&1 | grep -v 'Failed to import' | tee -a "$LOG"
  status=("${PIPESTATUS[@]}")
  ((status[0] == 0)) || { say "eval_success failed: exit ${status[0]}"; failed=1; }
fi

left=$((540 - (SECONDS - start)))
if ((left > 90)) && [[ "${SWEEPS:-}" != none ]]; then
  say "sweep_success within $((left - 60)) s"
  # SWEEP_ARGS: more sweep_success flags, e.g. "--rhos=0.8,0.6 --r-max=" (no r_max points)
  # shellcheck disable=SC2086
  timeout "$left" python3 experiments/sweep_success.py --model "${MODEL:-policy_cpu}" \
    --seeds "${SEEDS:-128}" --sweeps "${SWEEPS:-r_max,eta,reinit}" --budget-s $((left - 60)) \
    --checkpoint "$CHECKPOINT" --out "$OUT/results" ${SWEEP_ARGS:-} 2>&1 \
    | grep -v 'Failed to import' | tee -a "$LOG"
fi
tar -cf "$OUT/results.tar" -C "$OUT" results && rm -rf "$OUT/results"
say "done"
exit "${failed:-0}"
