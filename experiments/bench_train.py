"""Times `training.train_step` (openpi's flow-matching loss, AdamW) on each model runtime, side by side.

The fast runtime computes the training velocity as a prefix pass then one suffix pass over its K/V
cache with the unrolled, fused layers of inference (`models.fast.velocity`); the reference runtime
is openpi's joint block-causal pass through the linen ``nn.scan`` stacks. Same params, same data,
same keys: the loss sequences must agree (to bf16 rounding in bf16), and the table gives ms per
update, samples per second and the first call (compile + one step) for each.

Writes ``experiments/results/bench_train_<device>[_small].{json,md}`` with command, commit, device,
date and jax version.

Usage:
  python experiments/bench_train.py --batch 16 --steps 4        # CPU
  JAX_PLATFORMS=cuda python experiments/bench_train.py          # GPU: policy_small, batch 256
  python experiments/bench_train.py --small                     # smoke: tiny model, seconds
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import device_tag, run_record, write_results

from depthcache_jax import models, sim, training

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def synthetic_dataset(model, rows: int, seed: int = 0):
    """A `Dataset` of ``rows`` random samples (uint8 images per camera, chunks in [-1, 1]) and the
    text table of 4 tasks (12 valid tokens each): the shapes `train_policy` trains on."""
    rng = np.random.default_rng(seed)
    size = model.vision.image_size
    rgb = tuple(
        jnp.asarray(rng.integers(0, 256, (rows, size, size, 3), dtype=np.uint8))
        for _ in sim.CAMERAS
    )
    chunk = jnp.asarray(rng.uniform(-1, 1, (rows, model.action_horizon, 7)), jnp.float32)
    samples = training.Samples(
        rgb=rgb,
        chunk=chunk,
        task=jnp.asarray(rng.integers(0, 4, rows), jnp.int32),
        aux=jnp.zeros((rows, 4, 3), jnp.float32),
        state=jnp.asarray(rng.uniform(-1, 1, (rows, model.state_tokens)), jnp.float32),
    )
    length = model.max_token_len
    text = (
        jnp.asarray(rng.integers(1, model.vocab_size, (4, length)), jnp.int32),
        jnp.broadcast_to(jnp.arange(length) < min(12, length), (4, length)),
    )
    return training.Dataset(samples=samples, size=jnp.asarray(rows, jnp.int32)), text


def bench_runtime(model, data, text, *, batch: int, steps: int, shift: int, seed: int) -> dict:
    """First call and steady-state ms per `train_step` of ``model`` (its runtime), same keys."""
    optimizer = training.make_optimizer(4e-4, 1000)
    params = training.init_policy_params(model, jax.random.key(seed))
    state = training.init_train_state(params, optimizer)
    keys = jax.random.split(jax.random.key(seed + 1), steps + 1)
    run = lambda state, key: training.train_step(
        model, optimizer, state, data, text, key, batch=batch, shift=shift
    )
    start = time.perf_counter()
    state, loss = run(state, keys[0])
    losses = [float(loss)]  # a host sync: the first call is compile + one step
    first_s = time.perf_counter() - start
    millis = []
    for key in keys[1:]:
        start = time.perf_counter()
        state, loss = run(state, key)
        loss.block_until_ready()
        millis.append((time.perf_counter() - start) * 1e3)
        losses.append(float(loss))
    median = float(np.median(millis))
    return {
        "runtime": model.runtime,
        "first_call_s": first_s,
        "ms_per_step_median": median,
        "ms_per_step_min": float(np.min(millis)),
        "samples_per_s": batch / median * 1e3,
        "losses": losses,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", default="policy_small", choices=("policy_cpu", "policy_small", "tiny")
    )
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20, help="timed steps after the first call")
    parser.add_argument("--shift", type=int, default=3)
    parser.add_argument("--runtimes", default="fast,reference")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--results", default=RESULTS)
    parser.add_argument("--small", action="store_true", help="smoke: tiny model, batch 4, 2 steps")
    args = parser.parse_args(argv)
    if args.small:
        args.model, args.batch, args.steps, args.dtype = "tiny", 4, 2, "float32"
    base = models.get_config(args.model).replace(dtype=args.dtype)
    if args.model == "tiny":
        base = base.replace(cameras=base.cameras[:2])  # the sim's two cameras, as train_policy
    data, text = synthetic_dataset(base, max(4 * args.batch, 64), args.seed)
    rows = []
    for runtime in args.runtimes.split(","):
        model = base.replace(runtime=runtime)
        row = bench_runtime(
            model, data, text, batch=args.batch, steps=args.steps, shift=args.shift, seed=args.seed
        )
        print(
            f"{runtime}: {row['ms_per_step_median']:.1f} ms/step "
            f"({row['samples_per_s']:.0f} samples/s), first call {row['first_call_s']:.1f} s",
            flush=True,
        )
        rows.append(row)
    first = np.asarray(rows[0]["losses"])
    for row in rows:
        row["loss_max_abs_diff_vs_first"] = float(np.abs(np.asarray(row["losses"]) - first).max())
    slowest = max(row["ms_per_step_median"] for row in rows)
    result = {
        **run_record("bench_train", __file__, argv),
        "model": args.model,
        "dtype": args.dtype,
        "batch": args.batch,
        "steps": args.steps,
        "rows": rows,
    }
    lines = [
        f"# `train_step` per model runtime ({args.model}, {args.dtype}, batch {args.batch})",
        "",
        f"- command: `{result['command']}`",
        f"- commit: `{result['git_commit']}`",
        f"- device: `{result['platform']}:{result['device']}`",
        f"- date: `{result['date']}`",
        f"- jax: `{result['jax_version']}`",
        f"- same params, data and keys for every runtime; median of {args.steps} steps after the "
        "first call (compile + one step)",
        "",
        "| runtime | ms / step | samples / s | speedup over slowest | first call s "
        "| max loss diff vs first row |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['runtime']} | {row['ms_per_step_median']:.1f} | {row['samples_per_s']:.0f} "
            f"| {slowest / row['ms_per_step_median']:.2f}× | {row['first_call_s']:.1f} "
            f"| {row['loss_max_abs_diff_vs_first']:.2e} |"
        )
    suffix = "_small" if args.small else ""
    write_results(os.path.join(args.results, f"bench_train_{device_tag()}{suffix}"), result, lines)
    return result


if __name__ == "__main__":
    main()
