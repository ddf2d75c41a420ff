"""The compressor step on states and frames captured from the deployment loop, warm and cold.

`bench_step` times the step on synthetic frames, each call repeated on the same state and frame.
In the loop (`bench_latency`) the same step costs more. This driver says why, on the real thing:
it runs `policy_cpu`'s deployment loop (`deploy.observe` → `compress` → `act_compact` →
`finish`, the trained checkpoint driving) for ``--calls`` calls, keeps every call's compressor
state and frame, then times `deploy.compress` on each of them:

- **warm:** the call repeated ``--reps`` times back to back (what `bench_step` measures);
- **after a model call:** each timed call follows one model call (`deploy.act_compact`), as in the
  loop, where the model and the physics run between two compressor steps.

Medians per call, then the median over the calls past the first ``--skip`` (warmup), split by the
wrist's mode. Run it once with XLA's default threading and once with
``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"`` to see the
thread pool's share (the flags are recorded in the result).

    python experiments/bench_loop_step.py --compressors depthcache,identity --out /tmp/loop_step
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import device_tag, run_record, write_results  # noqa: E402

from depthcache_jax import compressors, deploy, models, rollout, sim  # noqa: E402
from depthcache_jax.types import AUX_MERGE  # noqa: E402


def capture(cfg, params, text, calls: int, seed: int) -> list:
    """``[(compressor state, frame)]`` of ``calls`` consecutive calls of the deployment loop."""
    loop = deploy._init_loop(cfg, jax.random.key(seed))
    pairs = []
    for _ in range(calls):
        frame, _, carrying = deploy.observe(cfg, params, loop)
        pairs.append((loop.compressor, frame))
        reduced, state = deploy.compress(cfg, loop.compressor, frame)
        key = deploy.sampling_key(loop)
        chunk, attention, kept, used = deploy.act_compact(cfg, params, text, reduced, 512, key)
        loop, _ = deploy.finish(cfg, loop, state, chunk, attention, kept, used, carrying)
    return jax.block_until_ready(pairs)


def time_calls(cfg, params, text, pairs, reps: int) -> list[dict]:
    """Per captured call: the wrist's mode, warm ms and ms after a model call (medians)."""
    rows = []
    model_call = lambda r: deploy.act_compact(cfg, params, text, r, 512, jax.random.key(0))
    for state, frame in pairs:
        reduced, after = jax.block_until_ready(deploy.compress(cfg, state, frame))
        jax.block_until_ready(model_call(reduced))
        warm, cold = [], []
        for _ in range(reps):
            start = time.perf_counter()
            jax.block_until_ready(deploy.compress(cfg, state, frame))
            warm.append(time.perf_counter() - start)
        for _ in range(reps):
            jax.block_until_ready(model_call(reduced))
            start = time.perf_counter()
            jax.block_until_ready(deploy.compress(cfg, state, frame))
            cold.append(time.perf_counter() - start)
        mode = getattr(after, "aux_mode", None)
        wrist = "merge" if mode is not None and int(mode) == AUX_MERGE else "full"
        rows.append(
            {"wrist": wrist, "warm_ms": 1e3 * np.median(warm), "cold_ms": 1e3 * np.median(cold)}
        )
    return rows


def summarize(rows: list[dict]) -> dict:
    groups = {"all": rows, **{w: [r for r in rows if r["wrist"] == w] for w in ("merge", "full")}}
    return {
        name: {
            "calls": len(group),
            **{k: float(np.median([r[k] for r in group])) for k in ("warm_ms", "cold_ms")},
        }
        for name, group in groups.items()
        if group
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compressors", default="depthcache,identity")
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--checkpoint", default=str(ROOT / "depthcache_jax/checkpoints/policy_cpu"))
    parser.add_argument("--calls", type=int, default=40)
    parser.add_argument("--skip", type=int, default=8, help="calls left out of the summary")
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", default=str(ROOT / "experiments/results"))
    args = parser.parse_args(argv)

    base = models.get_config("policy_cpu")
    model = base.replace(runtime="fast")
    weights = models.load_openpi_params(pathlib.Path(args.checkpoint), base)
    params = jax.block_until_ready(models.prepare_params(model, weights))
    task = sim.make(args.task, resolution=64)
    result = {
        **run_record("bench_loop_step", __file__, argv),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "checkpoint": args.checkpoint,
        "task": args.task,
        "rows": {},
    }
    for name in [n for n in args.compressors.split(",") if n]:
        cfg = rollout.make_loop_config(task, model, compressors.get(name), num_calls=args.calls)
        text = rollout.instruction_tokens(cfg)
        pairs = capture(cfg, params, text, args.calls, args.seed)
        rows = time_calls(cfg, params, text, pairs[args.skip :], args.reps)
        result["rows"][name] = {"summary": summarize(rows), "calls": rows}
        print(name, result["rows"][name]["summary"], flush=True)
    lines = [
        f"# The compressor step on states and frames from the loop ({result['device']})",
        "",
        *(f"- {k}: `{result[k]}`" for k in ("command", "git_commit", "date", "xla_flags")),
        f"- `policy_cpu` ({args.checkpoint}), {args.task}, calls {args.skip}–{args.calls - 1}"
        f" of the loop, {args.reps} reps each; medians in ms",
        "",
        "| compressor | wrist | calls | warm | after a model call |",
        "|---|---|---|---|---|",
    ]
    for name, entry in result["rows"].items():
        for group, s in entry["summary"].items():
            lines.append(
                f"| {name} | {group} | {s['calls']} | {s['warm_ms']:.3f} | {s['cold_ms']:.3f} |"
            )
    write_results(os.path.join(args.out, f"bench_loop_step_{device_tag()}"), result, lines)
    return result


if __name__ == "__main__":
    main()
