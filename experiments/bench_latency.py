"""End-to-end latency of the pi0.5 closed loop with each compressor, side by side in one run.

Every compressor runs the same MJX episode seeds through the bucketed deployment loop
(`depthcache_jax.deploy.run_deployment`): render both cameras → SigLIP → compressor → compact to
the smallest bucket ≥ the valid count → `sample_actions` (10 Euler steps) → MJX. The model is the
full pi0.5 (3.35B) with random weights in bf16 (timings do not depend on the weights), batch 1,
on openpi's *lean* layout — two cameras (the masked right wrist dropped) and only the valid prompt
tokens — so the baseline is already the well-compiled, output-preserving one; openpi's fixed
768 + 200 layout is slower still (see bench_model).

Reported per compressor: image tokens per call (mean), retention ρ, and the medians of the model
call (compact + sample_actions), the compressor step, the host read of the count, and the whole
control step; speedup = identity's model+compressor time / this compressor's. Calls that compile
(the first call and the first call of each new bucket) are excluded from the medians.

Run (GPU machine)::

    python experiments/bench_latency.py --compressors identity,depthcache,fastv --calls 32

CPU smoke run (tiny model, 32² renders)::

    python experiments/bench_latency.py --small

Writes ``experiments/results/bench_latency_<device>.{json,md}`` (command, commit, device, date).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import provenance  # noqa: E402

from depthcache_jax import deploy, models, rollout  # noqa: E402


def compile_free_median(values, buckets) -> float:
    """Median over calls that did not compile: not the first, not the first of a new bucket."""
    seen, keep = set(), []
    for index, (value, bucket) in enumerate(zip(values, buckets, strict=True)):
        if index > 0 and bucket in seen:
            keep.append(value)
        seen.add(bucket)
    return float(np.median(keep)) if keep else float("nan")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--compressors", default="identity,depthcache,fastv")
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--calls", type=int, default=32, help="model calls per compressor")
    parser.add_argument("--text-len", type=int, default=32, help="lean text slots")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--small", action="store_true", help="tiny model, 32² renders (CPU)")
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)

    if args.small:
        model = models.get_config("tiny")
        args.calls = min(args.calls, 8)
    else:
        model = models.get_config("pi05_libero")
    # Lean layout: the two real cameras and only the prompt's slots.
    model = model.replace(cameras=model.cameras[:2], max_token_len=args.text_len)
    params = models.init_params(model, jax.random.key(args.seed))
    if not args.small:
        params = jax.tree.map(lambda x: x.astype(jax.numpy.bfloat16), params)
    rows = []
    for name in args.compressors.split(","):
        cfg = rollout.make_loop_config(args.task, model, name, num_calls=args.calls)
        text = rollout.instruction_tokens(cfg)
        records, stats = deploy.run_deployment(
            cfg, params, text, jax.random.key(args.seed), num_calls=args.calls
        )
        med = lambda values: compile_free_median(values, stats.buckets)  # noqa: B023
        model_ms, compress_ms = med(stats.model_ms), med(stats.compress_ms)
        rows.append(
            {
                "compressor": name,
                "tokens_mean": float(np.mean(stats.counts)),
                "retention": float(np.mean(stats.counts)) / cfg.num_tokens,
                "buckets": sorted(set(stats.buckets)),
                "model_ms": model_ms,
                "compress_ms": compress_ms,
                "read_ms": med(stats.read_ms),
                "observe_ms": med(stats.observe_ms),
                "call_ms": med(stats.total_ms),
                "policy_ms": model_ms + compress_ms,
                "padding_waste": stats.padding_waste(),
                "model_compiles": stats.summary()["model_compiles"],
            }
        )
        print(json.dumps(rows[-1]))
    base = next((r["policy_ms"] for r in rows if r["compressor"] == "identity"), None)
    for row in rows:
        row["speedup"] = base / row["policy_ms"] if base else float("nan")

    info = {"provenance": provenance(), "model": model.name, "calls": args.calls, "rows": rows}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = "cpu" if jax.devices()[0].platform == "cpu" else "gpu"
    stem = out / f"bench_latency_{device}{'_small' if args.small else ''}"
    stem.with_suffix(".json").write_text(json.dumps(info, indent=2))
    lines = [
        f"# End-to-end latency, {model.name} lean layout, {args.task}, batch 1",
        "",
        *(f"- {k}: `{v}`" for k, v in info["provenance"].items()),
        "",
        "Medians over non-compiling calls (ms). policy = compressor + compact + sample_actions;",
        "speedup = identity's policy time / this one's. call = the whole control step (render,",
        "encode, compress, model, MJX).",
        "",
        "| compressor | tokens/call | ρ | buckets | compressor | model | policy | call | speedup | padding |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['compressor']} | {r['tokens_mean']:.0f} | {r['retention']:.2f} | "
            f"{r['buckets']} | {r['compress_ms']:.2f} | {r['model_ms']:.1f} | "
            f"{r['policy_ms']:.1f} | {r['call_ms']:.1f} | {r['speedup']:.2f}× | "
            f"{r['padding_waste']:.2f} |"
        )
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
