"""Where DepthCache's `step` spends its time on this device: per component, per stage, per kernel.

Issue 11 asks for `step` at ≤ 0.2 ms (batch 1) and ≤ 20 µs per robot (vmap 64) on one GPU and
measured 1.71 ms and 75.6 µs. This driver says why, three ways, all in one run:

* **Components off, one at a time** (the paper's ablation switches and two cost knobs): the whole
  `step` is timed with each of ``use_auxiliary``, ``use_reinit`` + ``use_restore``,
  ``use_depth_partition`` off, ``depth_reduce="mean"``, ``kmeans_iters=2`` and
  ``merge_rounds=1``; the difference to the full config is that component's cost.
* **Leaf stages alone** (`patch_depth`, `edge_strength`, `sanitize_views`, one bipartite round,
  `reduce_views`, the warmup initialisation), each under its own ``jit``.
* **Kernel count**: the number of launched operations in the compiled program's entry computation
  (fusions, sorts, scatters, custom calls, copies, loops), next to the time. A step that takes
  ~5 µs per launched kernel is launch-bound; fewer, larger kernels are the fix, not less arithmetic.

Each configuration is timed at batch 1 (``block_until_ready`` per call; a state in the merging
phase) and under ``vmap`` at ``--batches`` (default 1 and 64), compile excluded. The episode is the
synthetic pi0.5 layout of `bench_step` (2 views × 256 patches × 2048, depth 224²).

Writes ``profile_step_<device>[_<tag>].{json,md}`` with command, commit, device, date. ``--tag``
names a run with other ``XLA_FLAGS`` (e.g. command buffers), which must be set before JAX starts.

Usage:
  python experiments/profile_step.py --small            # CPU smoke: 4x4 grid, seconds
  JAX_PLATFORMS=cuda python experiments/profile_step.py --out $OUT
"""

from __future__ import annotations

import argparse
import dataclasses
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
from depthcache_jax.depth import edge_strength, patch_depth, sort_network, to_patches
from depthcache_jax.matching import bipartite_round, group_tokens, reduce_views
from depthcache_jax.partition import partition
from depthcache_jax.protection import protection_set
from depthcache_jax.sanitize import sanitize_views
from depthcache_jax.synthetic import make_episode

#: Opcodes of entry-computation instructions that launch no kernel of their own.
_NO_LAUNCH = {
    "parameter",
    "constant",
    "get-tuple-element",
    "tuple",
    "bitcast",
    "after-all",
    "partition-id",
    "replica-id",
}


def variants(cfg: DepthCacheConfig) -> dict[str, DepthCacheConfig]:
    """The full config and one config per component switched off (or made cheaper)."""
    return {
        "full": cfg,
        "no auxiliary (wrist never merged)": dataclasses.replace(cfg, use_auxiliary=False),
        "no change detection (restore, re-init)": dataclasses.replace(
            cfg, use_reinit=False, use_restore=False
        ),
        "no depth partition (no K-Means)": dataclasses.replace(cfg, use_depth_partition=False),
        "depth mean, not median (no per-patch sort)": dataclasses.replace(cfg, depth_reduce="mean"),
        "kmeans_iters 2 (of 10)": dataclasses.replace(cfg, kmeans_iters=2),
        "merge_rounds 1": dataclasses.replace(cfg, merge_rounds=1),
    }


def launches(compiled) -> dict:
    """Kernel-launching instructions of the compiled entry computation, by opcode."""
    text = compiled.as_text()
    entry = text[text.index("ENTRY") :] if "ENTRY" in text else text
    body = entry[: entry.find("\n}")] if "\n}" in entry else entry
    counts: dict[str, int] = {}
    for line in body.splitlines()[1:]:
        match = re.search(r"=\s*[^=]*?\s([a-z][a-z0-9-]*)\(", line)
        if not match:
            continue
        opcode = match.group(1)
        if opcode not in _NO_LAUNCH:
            counts[opcode] = counts.get(opcode, 0) + 1
    return {"total": sum(counts.values()), "by_opcode": dict(sorted(counts.items()))}


def time_compiled(compiled, args, iters: int) -> float:
    """Median ms of ``compiled(*args)`` with ``block_until_ready`` per call (after 3 warm calls)."""
    for _ in range(3):
        jax.block_until_ready(compiled(*args))
    millis = []
    for _ in range(iters):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        millis.append((time.perf_counter() - start) * 1e3)
    return float(np.median(millis))


def measure(fn, args, iters: int) -> dict:
    """Compile ``fn`` (jitted) for ``args``; its median ms, compile s and launch count."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    return {
        "median_ms": time_compiled(compiled, args, iters),
        "compile_s": round(compile_s, 2),
        "launches": launches(compiled),
    }


def merging_state(cfg: DepthCacheConfig, frames, steps: int):
    """The state after ``steps`` frames (past warmup: merging), and the next frame."""
    run = jax.jit(lambda s, f: step(cfg, s, f)[1])
    state = init(cfg)
    for t in range(steps):
        state = run(state, jax.tree.map(lambda leaf, t=t: leaf[t], frames))
    return state, jax.tree.map(lambda leaf: leaf[steps], frames)


def stage_functions(cfg: DepthCacheConfig, state, frame) -> dict:
    """Leaf stages of `step` with this frame's inputs: ``{name: (fn, args)}``."""
    view = cfg.primary
    index = cfg.primary_index
    tokens = frame.tokens[index]
    depth_map = frame.depth[index]
    depth, known, _ = patch_depth(depth_map, view.grid, cfg.depth_reduce, cfg.min_valid_fraction)
    edge = edge_strength(depth_map, view.grid, cfg.edge_relative)
    attention = frame.attention[: view.num_patches].astype(jnp.float32)
    assignment = state.assignment
    wanted = jnp.full((cfg.num_slots,), 8, jnp.int32)

    def warmup_init(attention, edge, known, depth):
        protected, _ = protection_set(
            attention,
            edge,
            known,
            num_std=cfg.attention_std,
            edge_threshold=cfg.edge_threshold,
            enabled=cfg.use_protection,
        )
        return partition(cfg, depth, known, protected)

    def one_round(tokens, assignment, region, wanted):
        group, _ = group_tokens(tokens, assignment)
        is_token = assignment == jnp.arange(tokens.shape[0])
        return bipartite_round(group, is_token, region, wanted)

    return {
        "sanitize_views (both views)": (lambda t: sanitize_views(t), (tuple(frame.tokens),)),
        "patch_depth median": (
            lambda d: patch_depth(d, view.grid, "median", cfg.min_valid_fraction),
            (depth_map,),
        ),
        # The median's per-patch pixel sort both ways: `patch_depth` uses the min/max network on
        # the CPU and XLA's sort elsewhere; these two rows say which is faster on this device.
        "pixel sort: XLA sort": (
            lambda d: jnp.sort(to_patches(d, view.grid), axis=-1),
            (depth_map,),
        ),
        "pixel sort: min/max network": (
            lambda d: sort_network(to_patches(d, view.grid)),
            (depth_map,),
        ),
        "patch_depth mean": (
            lambda d: patch_depth(d, view.grid, "mean", cfg.min_valid_fraction),
            (depth_map,),
        ),
        "edge_strength": (lambda d: edge_strength(d, view.grid, cfg.edge_relative), (depth_map,)),
        "warmup init (protection + K-Means)": (warmup_init, (attention, edge, known, depth)),
        "one bipartite round (group + match)": (
            one_round,
            (tokens, assignment, state.region, wanted),
        ),
        "reduce_views (both views)": (
            lambda t, a: reduce_views(t, a),
            (tuple(frame.tokens), (assignment, jnp.arange(cfg.views[1].num_patches))),
        ),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="1,64", help="vmap batch sizes")
    parser.add_argument("--iters", type=int, default=30, help="timed calls per measurement")
    parser.add_argument("--tag", default="", help="suffix naming this run's XLA_FLAGS")
    parser.add_argument("--budget-s", type=float, default=240.0, help="stop starting new rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    parser.add_argument("--small", action="store_true", help="4x4 grid, 8-wide tokens (smoke)")
    args = parser.parse_args(argv)
    begin = time.perf_counter()

    cfg = DepthCacheConfig(views=pi05_views(32, 4, 8)) if args.small else DepthCacheConfig()
    device = jax.devices()[0]
    tag = re.sub(r"[^a-z0-9]+", "_", device.device_kind.lower()).strip("_")
    tag += ("_small" if args.small else "") + (f"_{args.tag}" if args.tag else "")
    batches = [int(b) for b in args.batches.split(",") if b]
    frames = jax.block_until_ready(make_episode(cfg, jax.random.key(args.seed), 24))
    print(f"device: {device.device_kind}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")

    result = {
        **run_record(
            "profile_step", __file__, argv, ("depthcache_jax", "experiments/profile_step.py")
        ),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average_1_5_15": list(os.getloadavg()),
        "batches": batches,
        "components": [],
        "stages": [],
        "stopped_by_budget": False,
    }
    stem = os.path.join(args.out, f"profile_step_{tag}")
    os.makedirs(args.out, exist_ok=True)

    def write():
        with open(stem + ".json", "w") as handle:
            json.dump(result, handle, indent=2)
        with open(stem + ".md", "w") as handle:
            handle.write(render(result))

    for name, variant in variants(cfg).items():
        if time.perf_counter() - begin > args.budget_s:
            result["stopped_by_budget"] = True
            break
        state, frame = merging_state(variant, frames, 12)
        row = {"name": name}
        for batch in batches:
            stack = lambda tree, b=batch: jax.tree.map(lambda x: jnp.stack([x] * b), tree)
            fn = jax.vmap(lambda s, f, v=variant: step(v, s, f))
            row[f"batch{batch}"] = measure(fn, (stack(state), stack(frame)), args.iters)
        # Batch 1 without vmap: what a single robot's deployment loop calls.
        row["single"] = measure(lambda s, f, v=variant: step(v, s, f), (state, frame), args.iters)
        result["components"].append(row)
        print(
            f"{name:45s} single {row['single']['median_ms']:.3f} ms "
            f"({row['single']['launches']['total']} launches); "
            + ", ".join(f"vmap {b} {row[f'batch{b}']['median_ms']:.3f} ms" for b in batches),
            flush=True,
        )
        write()

    state, frame = merging_state(cfg, frames, 12)
    for name, (fn, fn_args) in stage_functions(cfg, state, frame).items():
        if time.perf_counter() - begin > args.budget_s:
            result["stopped_by_budget"] = True
            break
        row = {"name": name, "single": measure(fn, fn_args, args.iters)}
        batch = max(batches)
        stacked = jax.tree.map(lambda x, b=batch: jnp.stack([x] * b), fn_args)
        row[f"batch{batch}"] = measure(jax.vmap(fn), stacked, args.iters)
        result["stages"].append(row)
        print(
            f"stage {name:40s} single {row['single']['median_ms']:.3f} ms "
            f"({row['single']['launches']['total']} launches), vmap {batch} "
            f"{row[f'batch{batch}']['median_ms']:.3f} ms",
            flush=True,
        )
        write()
    result["wall_s"] = round(time.perf_counter() - begin, 1)
    write()
    print(f"wrote {stem}.json and {stem}.md")
    return result


def render(result: dict) -> str:
    batches = result["batches"]
    full = next((r for r in result["components"] if r["name"] == "full"), None)
    lines = [
        f"# profile_step on {result['device']}",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {result['device']} ({result['platform']}), jax {result['jax_version']}",
        f"- date: {result['date']}",
        f"- XLA_FLAGS: `{result['xla_flags']}`",
        f"- host load average at the start: {result['load_average_1_5_15']}",
        "",
        "## The whole `step`, one component off at a time (merging-phase state)",
        "",
        "Launches: kernel-launching instructions of the compiled program (single robot). "
        "Δ: saved against the full config.",
        "",
        "| config | single ms | launches | Δ single ms | "
        + " | ".join(f"vmap {b} ms | µs/robot" for b in batches)
        + " |",
        "|---|---|---|---|" + "---|---|" * len(batches),
    ]
    for row in result["components"]:
        single = row["single"]["median_ms"]
        delta = "" if full is None or row is full else f"{full['single']['median_ms'] - single:.3f}"
        cells = [
            row["name"],
            f"{single:.3f}",
            str(row["single"]["launches"]["total"]),
            delta,
        ]
        for b in batches:
            ms = row[f"batch{b}"]["median_ms"]
            cells += [f"{ms:.3f}", f"{1e3 * ms / b:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if full is not None:
        ops = full["single"]["launches"]["by_opcode"]
        lines += [
            "",
            "Full config, launches by opcode: "
            + ", ".join(f"{k} {v}" for k, v in sorted(ops.items(), key=lambda kv: -kv[1])),
        ]
    if result["stages"]:
        batch = max(batches)
        lines += [
            "",
            "## Leaf stages alone",
            "",
            f"| stage | single ms | launches | vmap {batch} ms | µs/robot |",
            "|---|---|---|---|---|",
        ]
        for row in result["stages"]:
            ms = row[f"batch{batch}"]["median_ms"]
            lines.append(
                f"| {row['name']} | {row['single']['median_ms']:.3f} | "
                f"{row['single']['launches']['total']} | {ms:.3f} | {1e3 * ms / batch:.1f} |"
            )
    if result["stopped_by_budget"]:
        lines += ["", "Stopped by --budget-s: the rows above are all that ran."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
