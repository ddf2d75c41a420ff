#!/usr/bin/env bash
# Issue 35's ρ–success frontier at 128 held-out seeds in one GPU command (≤ 10 min): several
# `sweep_success` processes side by side on the one GPU (each point is a compile, which runs on the
# host's cores, so three processes make three points at a time), every one on both policies in
# turn (the second policy's compiles come from the shared cache). Each process rewrites its files
# after every point and stops starting points after its budget, so whatever ran comes back.
#   run(command="bash experiments/gpu_frontier.sh <commit>", carry=[".whl"], timeout_s=600)
# DepthCache's points are its preset at other ρ floors (`sweep_success --sweeps floor`: the wrist's
# Merge cap raised to 0.9, so the floor alone sets ρ).
# Environment: DEPTHCACHE (depthcache_balanced), RHOS (0.8,0.6,0.5), FLOORS (0.8,0.6,0.5), SEEDS
# (128), BUDGET_S (500, per process, both policies together).
# Writes $OUT/frontier.tar (one folder per process and policy: sweep_success_<gpu>.{json,md}) and
# $OUT/gpu_frontier.log; `sweep_success --merge` makes one table of them.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/gpu_frontier}
source experiments/gpu_setup.sh gpu_frontier
export DEPTHCACHE_COMMIT="${1:-unknown}+wt" XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>&1 | tee -a "$LOG"
mkdir -p "$OUT/frontier"
common=(--tasks pick_place,stack,sort,perturb --seeds "${SEEDS:-128}" --seed 0
  --depthcache "${DEPTHCACHE:-depthcache_balanced}" --rhos "${RHOS:-0.8,0.6,0.5}")
part() {  # part <name> <sweep_success flags...>: both policies, one after the other
  local name=$1 begin=$SECONDS policy
  shift
  for policy in policy_cpu policy_cpu_aug; do
    local left=$((${BUDGET_S:-500} - (SECONDS - begin)))
    ((left > 60)) || { say "$name/$policy: no time left"; continue; }
    say "$name/$policy: within $left s"
    timeout "$((left + 60))" python3 experiments/sweep_success.py "${common[@]}" "$@" \
      --budget-s "$left" --checkpoint "depthcache_jax/checkpoints/$policy" \
      --out "$OUT/frontier/${name}_$policy" >"$OUT/frontier/${name}_$policy.log" 2>&1
    say "$name/$policy: exit $?"
  done
}
part depthcache --sweeps floor --rho-floors "${FLOORS:-0.8,0.6,0.5}" &
part tome --sweeps curve --no-references --curve-compressors tome_uniform --r-max= --aux-ratios= &
part random --sweeps curve --no-references --curve-compressors random --r-max= --aux-ratios= &
wait
tar -cf "$OUT/frontier.tar" -C "$OUT" frontier && rm -rf "$OUT/frontier"
say "done"
