"""Times DepthCache's `step` alone under jit: pi0.5 layout (2 views x 256 patches x 2048).

Batch 1: the median ms per step over a whole synthetic episode (default 60 steps, so warmup,
progressive merging, an eq. (3) restore and eq. (4) re-initializations are all in it), with
``block_until_ready`` after every step and compilation excluded (AOT ``lower().compile()``).
Batches (default 1 and 64) under ``jax.vmap``: robot b at step t sees episode frame
``(t + 7 b) mod T``, so the robots are at different phases of the cycle (as unsynchronised robots
are; under vmap both ``lax.cond`` branches run anyway); median ms per batched step over
``--batch-steps`` steps.

Writes ``experiments/results/bench_step_<device>[_small].{json,md}`` with the command, git commit,
device, date and jax version. Runs unchanged on GPU. Targets (issue 11, reported, not tested): on a
GPU ≤ 0.2 ms per step at batch 1 and ≤ 20 µs per robot under vmap at batch 64.

Usage:
  python experiments/bench_step.py                      # CPU (default)
  JAX_PLATFORMS=cuda python experiments/bench_step.py   # GPU
  python experiments/bench_step.py --small              # smoke: 4x4 grid, 8-wide tokens, seconds
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import run_record

from depthcache_jax import DepthCacheConfig, init, step
from depthcache_jax.config import pi05_views
from depthcache_jax.synthetic import make_episode

TARGETS = {"cpu_ms_batch1": 10.0, "gpu_ms_batch1": 0.2, "gpu_us_per_robot_batch64": 20.0}


def _stats(millis) -> dict:
    values = np.asarray(millis)
    return {
        "median_ms": float(np.median(values)),
        "mean_ms": float(values.mean()),
        "p10_ms": float(np.percentile(values, 10)),
        "p90_ms": float(np.percentile(values, 90)),
        "min_ms": float(values.min()),
        "max_ms": float(values.max()),
    }


def bench_single(cfg, frames, num_steps):
    """Batch 1 over the episode; returns per-step ms and the token counts."""
    start = time.perf_counter()
    compiled = jax.jit(step, static_argnums=0).lower(cfg, init(cfg), _frame_at(frames, 0)).compile()
    compile_s = time.perf_counter() - start
    state = init(cfg)
    millis, counts, phases = [], [], []
    for t in range(num_steps):
        frame = jax.block_until_ready(_frame_at(frames, t))
        start = time.perf_counter()
        reduced, state = compiled(state, frame)
        jax.block_until_ready((reduced, state))
        millis.append((time.perf_counter() - start) * 1e3)
        counts.append(int(reduced.num_tokens))
        phases.append(int(state.phase))
    return millis, counts, phases, int(state.restore_count), int(state.reinit_count), compile_s


def _frame_at(frames, index):
    return jax.tree.map(lambda leaf: leaf[index], frames)


def bench_batch(cfg, frames, batch, num_steps):
    """``vmap`` over ``batch`` robots at staggered phases; returns per-step ms."""
    length = jax.tree.leaves(frames)[0].shape[0]
    batched_step = jax.jit(jax.vmap(step, in_axes=(None, 0, 0)), static_argnums=0)
    states = jax.vmap(lambda _: init(cfg))(jnp.arange(batch))
    offsets = 7 * np.arange(batch)
    gather = jax.jit(lambda idx: jax.tree.map(lambda leaf: leaf[idx], frames))
    first = gather(jnp.asarray(offsets % length))
    start = time.perf_counter()
    compiled = batched_step.lower(cfg, states, first).compile()
    compile_s = time.perf_counter() - start
    millis = []
    for t in range(num_steps):
        frame = jax.block_until_ready(gather(jnp.asarray((t + offsets) % length)))
        start = time.perf_counter()
        reduced, states = compiled(states, frame)
        jax.block_until_ready((reduced, states))
        millis.append((time.perf_counter() - start) * 1e3)
    return millis, compile_s


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60, help="episode length at batch 1 (>= 60)")
    parser.add_argument("--batches", default="1,64", help="comma-separated batch sizes")
    parser.add_argument("--batch-steps", type=int, default=20, help="timed steps per batch size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    parser.add_argument("--small", action="store_true", help="4x4 grid, 8-wide tokens (smoke)")
    args = parser.parse_args(argv)

    cfg = DepthCacheConfig(views=pi05_views(32, 4, 8)) if args.small else DepthCacheConfig()
    device = jax.devices()[0]
    kind = device.device_kind
    tag = re.sub(r"[^a-z0-9]+", "_", kind.lower()).strip("_") + ("_small" if args.small else "")
    print(f"device: {kind} ({device.platform}), jax {jax.__version__}", flush=True)
    frames = jax.block_until_ready(make_episode(cfg, jax.random.key(args.seed), args.steps))

    millis, counts, phases, restores, reinits, compile_s = bench_single(cfg, frames, args.steps)
    single = _stats(millis)
    merging = [m for m, p in zip(millis, phases, strict=True) if p == 1]
    warmup = [m for m, p in zip(millis, phases, strict=True) if p == 0]
    single.update(
        {
            "steps": args.steps,
            "compile_s": compile_s,
            "median_ms_merging_phase": float(np.median(merging)) if merging else None,
            "median_ms_warmup_phase": float(np.median(warmup)) if warmup else None,
            "restores": restores,
            "reinits": reinits,
            "tokens_mean": float(np.mean(counts)),
            "retention_rho": float(np.mean(counts) / cfg.num_tokens),
            "per_step_ms": millis,
            "tokens_per_step": counts,
        }
    )
    print(
        f"batch 1: median {single['median_ms']:.3f} ms/step over {args.steps} steps "
        f"(p10 {single['p10_ms']:.3f}, p90 {single['p90_ms']:.3f}); "
        f"{restores} restores, {reinits} re-inits, rho {single['retention_rho']:.3f}",
        flush=True,
    )

    batches = []
    for batch in [int(b) for b in args.batches.split(",") if b]:
        millis, compile_s = bench_batch(cfg, frames, batch, args.batch_steps)
        stats = _stats(millis)
        stats.update(
            {
                "batch": batch,
                "ms_per_robot": stats["median_ms"] / batch,
                "us_per_robot": 1e3 * stats["median_ms"] / batch,
                "compile_s": compile_s,
            }
        )
        batches.append(stats)
        print(
            f"vmap batch {batch:4d}: median {stats['median_ms']:.3f} ms/step, "
            f"{stats['us_per_robot']:.1f} us/robot",
            flush=True,
        )
    base = batches[0]["median_ms"] / batches[0]["batch"] if batches else None
    for stats in batches:
        stats["vs_linear"] = stats["median_ms"] / (base * stats["batch"]) if base else None

    result = {
        **run_record("bench_step", __file__, argv, ("depthcache_jax", "experiments/bench_step.py")),
        "num_devices": jax.device_count(),
        # Other jobs share small CPU machines; the load says how much the numbers can be trusted.
        "load_average_1_5_15": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "layout": {
            "views": [v.name for v in cfg.views],
            "patches_per_view": cfg.views[0].num_patches,
            "token_dim": cfg.views[0].token_dim,
            "depth_shape": list(cfg.primary.depth_shape),
        },
        "batch1": single,
        "vmap": batches,
        "targets": TARGETS,
    }
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"bench_step_{tag}")
    with open(stem + ".json", "w") as handle:
        json.dump(result, handle, indent=2)
    with open(stem + ".md", "w") as handle:
        handle.write(_markdown(result))
    print(f"wrote {stem}.json and {stem}.md")
    return result


def _markdown(result: dict) -> str:
    single = result["batch1"]
    target = TARGETS["gpu_ms_batch1" if result["platform"] == "gpu" else "cpu_ms_batch1"]
    lines = [
        f"# bench_step on {result['device']}",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {result['device']} ({result['platform']}), jax {result['jax_version']}",
        f"- date: {result['date']}",
        f"- host load average (1/5/15 min) at the end: {result['load_average_1_5_15']}, "
        f"{result['cpu_count']} CPUs",
        f"- layout: {len(result['layout']['views'])} views x {result['layout']['patches_per_view']}"
        f" patches x {result['layout']['token_dim']}, depth {result['layout']['depth_shape']}",
        "",
        "## Batch 1 (jit, block_until_ready every step, compile excluded)",
        "",
        "| steps | median ms | p10 | p90 | warmup median | merging median | restores | re-inits | ρ "
        "| compile s |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {single['steps']} | {single['median_ms']:.3f} | {single['p10_ms']:.3f} | "
        f"{single['p90_ms']:.3f} | {_fmt(single['median_ms_warmup_phase'])} | "
        f"{_fmt(single['median_ms_merging_phase'])} | {single['restores']} | {single['reinits']} | "
        f"{single['retention_rho']:.3f} | {_fmt(single.get('compile_s'))} |",
        "",
        f"Target (not a test): ≤ {target} ms/step at batch 1 on this platform "
        f"({'met' if single['median_ms'] <= target else 'NOT met'}). "
        "CPU target ≤ 10 ms on a 2-core CPU, GPU target ≤ 0.2 ms.",
        "",
        "## vmap over robots (staggered phases)",
        "",
        "| batch | median ms/step | µs/robot | vs linear from the smallest batch | compile s |",
        "|---|---|---|---|---|",
    ]
    for stats in result["vmap"]:
        lines.append(
            f"| {stats['batch']} | {stats['median_ms']:.3f} | {stats['us_per_robot']:.1f} | "
            f"{_fmt(stats['vs_linear'])} | {_fmt(stats.get('compile_s'))} |"
        )
    lines += ["", "Target: near-linear in batch (vs linear ≈ 1 or below)."]
    at64 = [stats for stats in result["vmap"] if stats["batch"] == 64]
    if result["platform"] == "gpu" and at64:
        us = at64[0]["us_per_robot"]
        target = TARGETS["gpu_us_per_robot_batch64"]
        lines.append(
            f"GPU target ≤ {target:.0f} µs per robot at batch 64: {us:.1f} µs "
            f"({'met' if us <= target else 'NOT met'})."
        )
    lines.append("")
    return "\n".join(lines)


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


if __name__ == "__main__":
    main()
