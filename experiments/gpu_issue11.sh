#!/usr/bin/env bash
# Issue 11 on one H100 in one command (under 9 minutes): bench_step, bench_model, bench_latency,
# pi0.5-sized random bf16 weights drawn on the device. Each driver stops starting new phases or
# rows at its --budget-s and rewrites its files after every row, and each runs under a timeout, so
# a slow compile costs rows, never the whole run.
#
# On the host, from the repository root, once (fills the git-ignored .whl/ for Python 3.12):
#   ../shared/device/fetch-wheels.sh
# Then on the GPU machine (the device tool):
#   run(command="bash experiments/gpu_issue11.sh <commit>", carry=[".whl"], timeout_s=600)
# <commit> is the hash the tree was sent from (the copy there has no .git); results name it.
#
# Writes under $OUT (7 files): bench_step_<gpu>.{json,md}, bench_model_<gpu>.{json,md},
# bench_latency_<gpu>.{json,md} and gpu_issue11.log. Copy them to experiments/results/.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/issue11}
source experiments/gpu_setup.sh gpu_issue11
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache DEPTHCACHE_COMMIT="${1:-unknown}+wt"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | tee -a "$LOG"
python3 -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())" \
  2>&1 | tee -a "$LOG"

say "bench_step (batch 1, vmap 64)"
timeout 150 python3 experiments/bench_step.py --layouts preset,pi05 --batches 64 --out "$OUT" \
  2>&1 | tee -a "$LOG"

say "bench_model (split, limits, fast vs reference)"
timeout 170 python3 experiments/bench_model.py --budget-s 110 --iters 20 --out "$OUT" \
  2>&1 | tee -a "$LOG"

say "bench_latency (openpi, lean, every compressor)"
timeout 200 python3 experiments/bench_latency.py --calls 16 --retention 0.66 --interleave --budget-s 140 --out "$OUT" \
  2>&1 | tee -a "$LOG"

say "done"
ls -la "$OUT" | tee -a "$LOG"
