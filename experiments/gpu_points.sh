#!/usr/bin/env bash
# Several `eval_success` points in one GPU command (≤ 10 min): one line of a list file is one run
# (one compressor on every task, `--tasks all`, in one compile), run LANES at a time on the one GPU
# (each compile runs on the host's cores) and in the file's order, every run under the time that is
# left, so whatever finished comes back.
#   run(command="bash experiments/gpu_points.sh <commit> <list>", carry=[".whl"], timeout_s=600)
# A line: <label> <policy> <eval_success flags...>, e.g.
#   B06 policy_cpu --compressors depthcache --set rho_floor=0.6
# ('#' lines and blank lines are skipped). Environment: SEEDS (128), SEED (0, the evaluation seeds;
# 7 are the calibration seeds), LANES (4), BUDGET_S (520, all runs together).
# Writes $OUT/points.tar (one folder per line: <label>_<policy>/eval_success_*) and $OUT/gpu_points.log.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/gpu_points}
source experiments/gpu_setup.sh gpu_points
export DEPTHCACHE_COMMIT="${1:-unknown}+wt" XLA_PYTHON_CLIENT_PREALLOCATE=false
LIST=${2:?usage: gpu_points.sh <commit> <list file>}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>&1 | tee -a "$LOG"
mkdir -p "$OUT/points"
deadline=$((SECONDS + ${BUDGET_S:-520}))
lane() {  # lane <k>: every LANES-th line of the list, starting at line k
  local k=$1 i=0 label policy flags
  grep -v '^\s*#' "$LIST" | grep -v '^\s*$' | while read -r label policy flags; do
    ((i++ % ${LANES:-4} == k)) || continue
    local left=$((deadline - SECONDS))
    ((left > 60)) || { say "$label/$policy: no time left"; continue; }
    say "$label/$policy: within $left s"
    # shellcheck disable=SC2086
    timeout "$left" python3 experiments/eval_success.py --tasks all --seeds "${SEEDS:-128}" \
      --seed "${SEED:-0}" --checkpoint "depthcache_jax/checkpoints/$policy" $flags \
      --out "$OUT/points/${label}_$policy" >"$OUT/points/${label}_$policy.log" 2>&1
    say "$label/$policy: exit $?"
  done
}
for ((k = 0; k < ${LANES:-4}; k++)); do lane "$k" & done
wait
tar -cf "$OUT/points.tar" -C "$OUT" points && rm -rf "$OUT/points"
say "done"
