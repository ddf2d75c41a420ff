"""Success rate per compressor, many seeds under ``vmap``: the closed loop of `depthcache_jax.rollout`.

For each compressor (by registry name) one jitted ``vmap(rollout)`` over ``--seeds`` environments
(different seeds → different initial scenes) runs one episode each (``⌈max_steps / execute⌉`` model
calls; an episode that succeeds early auto-resets and the rest is ignored). Reported per compressor:
success rate (episode 0 of every seed), image tokens per model call and retention ρ over episode 0,
compile and run wall time. The policy is the trained checkpoint (``checkpoints/<model>_<task>``)
when present, else random weights (then success is meaningless, and the result file says so).

Writes ``experiments/results/eval_success_<task>_<device>.{json,md}`` with command, commit, device
and date.

Usage:
  python experiments/eval_success.py --seeds 4 --compressors identity,depthcache          # CPU
  JAX_PLATFORMS=cuda python experiments/eval_success.py --seeds 64 \\
      --compressors identity,depthcache,tome_uniform,random,pool2x2,fastv                 # GPU
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import re
import sys
import time

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import dataclasses  # noqa: E402

from common import git_commit  # noqa: E402

from depthcache_jax import compressors, rollout  # noqa: E402
from depthcache_jax.cli import parse_overrides, resolve_loop  # noqa: E402


def evaluate(cfg, params, text, seeds: int, base_seed: int) -> dict:
    """One compressor: ``vmap(rollout)`` over seeds; success and tokens over episode 0."""
    keys = jax.random.split(jax.random.key(base_seed), seeds)
    batched = jax.jit(jax.vmap(rollout.rollout, in_axes=(None, None, None, 0)), static_argnums=0)
    start = time.perf_counter()
    compiled = batched.lower(cfg, params, text, keys).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    _, records = jax.block_until_ready(compiled(params, text, keys))
    run_s = time.perf_counter() - start
    records = jax.device_get(records)
    first = records.episode == 0  # [seeds, calls]
    success = (records.success & first).any(axis=1)
    tokens = np.where(first, records.num_tokens, 0).sum(axis=1) / np.maximum(first.sum(axis=1), 1)
    return {
        "seeds": seeds,
        "success_rate": float(success.mean()),
        "successes": int(success.sum()),
        "tokens_per_call_mean": float(tokens.mean()),
        "retention_rho": float(tokens.mean() / cfg.num_tokens),
        "calls_per_episode": cfg.calls_per_episode,
        "compile_s": compile_s,
        "run_s": run_s,
        "ms_per_call_per_env": run_s * 1e3 / (seeds * cfg.num_calls),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--compressors", default="identity,depthcache")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", default="policy_small", choices=("policy_small", "tiny"))
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--execute", type=int, default=None, help="default: policy.json, else 5")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="compressor override"
    )
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--sim-resolution", type=int, default=None)
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)

    model, params, note, names, base = resolve_loop(args)
    print(f"policy: {note}", flush=True)
    text = rollout.instruction_tokens(base)
    overrides = parse_overrides(args.set)
    results = {}
    for name in names:
        compressor = compressors.get(name)
        fields = {f.name for f in dataclasses.fields(compressor.config)}
        compressor = compressor.replace(**{k: v for k, v in overrides.items() if k in fields})
        cfg = rollout.make_loop_config(base.task, model, compressor, execute=args.execute)
        results[name] = evaluate(cfg, params, text, args.seeds, args.seed)
        r = results[name]
        print(
            f"{name:>20s}: success {r['successes']}/{r['seeds']}, tokens/call "
            f"{r['tokens_per_call_mean']:.1f} (rho {r['retention_rho']:.3f}), compile "
            f"{r['compile_s']:.1f} s, run {r['run_s']:.1f} s",
            flush=True,
        )
    device = jax.devices()[0]
    result = {
        "benchmark": "eval_success",
        "command": "python " + " ".join([os.path.relpath(__file__), *(argv or sys.argv[1:])]),
        "git_commit": git_commit(),
        "device": device.device_kind,
        "platform": device.platform,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "jax_version": jax.__version__,
        "task": args.task,
        "instruction": base.task.instruction,
        "policy": model.name,
        "weights": note,
        "execute": args.execute,
        "compressor_overrides": overrides,
        "num_tokens_total": base.num_tokens,
        "results": results,
    }
    tag = re.sub(r"[^a-z0-9]+", "_", device.device_kind.lower()).strip("_")
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"eval_success_{args.task}_{tag}")
    with open(stem + ".json", "w") as handle:
        json.dump(result, handle, indent=2)
    lines = [
        f"# eval_success: {args.task} on {device.device_kind}",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {device.device_kind} ({device.platform}), jax {jax.__version__}",
        f"- date: {result['date']}",
        f"- policy: {model.name}; {note}",
        f"- {base.num_tokens} image tokens uncompressed; {args.execute} actions per model call",
        "",
        "| compressor | success | tokens/call | ρ | compile s | run s | ms/call/env |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name} | {r['successes']}/{r['seeds']} ({r['success_rate']:.2f}) | "
            f"{r['tokens_per_call_mean']:.1f} | {r['retention_rho']:.3f} | {r['compile_s']:.1f} | "
            f"{r['run_s']:.1f} | {r['ms_per_call_per_env']:.2f} |"
        )
    with open(stem + ".md", "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print(f"wrote {stem}.json and {stem}.md")
    return result


if __name__ == "__main__":
    main()
