"""Latency of the pi0.5 model end to end (encode_images + sample_actions) vs image-token count.

Random weights in the compute dtype (bf16 for pi05, as `load_openpi_params` gives at inference),
batch 1, 10 Euler steps. For each case: warmup, then the median (and p10/p90) of ``--iters`` timed
calls, each blocked on its result before the clock stops (openpi's own ``infer_ms`` is not).

Cases (pi05; ``--small`` scales them to the tiny config's 16 tokens per camera):

- ``fixed768``: openpi's fixed layout, 3 cameras × 256 + 200 text slots (right wrist masked).
- ``cam512``: two cameras (the right wrist dropped), with 200 text slots or lean text.
- ``c400`` ... ``c256``: a compressor's output from two cameras (a fixed subset of the 512 tokens
  with their original position ids stands in for it; the compressor's own cost is not included),
  each with 200 text slots and with lean text (only the valid prompt tokens).
- ``fastv``: FastV at layer 2 inside the prefix (768 keep 384, 512 keep 256), lean text.

Usage::

    python experiments/bench_model.py                      # GPU, pi05, all cases
    python experiments/bench_model.py --cases fixed768,c256_lean --iters 30
    python experiments/bench_model.py --small              # CPU smoke test, tiny config

Writes ``bench_model[_small][_TAG].json`` and ``.md`` under ``--out`` (default
experiments/results/), each with the command, git commit, device and date. Every case compiles
its own ``sample_actions`` (tens of seconds on a GPU): split long runs with ``--cases``/``--tag``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from common import git_commit  # noqa: E402

from depthcache_jax import models  # noqa: E402

TEXT_VALID = 20  # a LIBERO-like prompt: ~20 valid tokens of openpi's 200 slots


def make_cases(config: models.ModelConfig) -> list[dict]:
    """Case list scaled to ``config``'s tokens per camera (256 for pi05)."""
    n = config.tokens_per_camera
    scale = n / 256
    text = config.max_token_len
    cases = [
        dict(name="fixed768", cameras=3, tokens=3 * n, text=text, masked_cameras=1),
        dict(name="fixed768_lean", cameras=3, tokens=3 * n, text=TEXT_VALID, masked_cameras=1),
        dict(name="cam512", cameras=2, tokens=2 * n, text=text),
        dict(name="cam512_lean", cameras=2, tokens=2 * n, text=TEXT_VALID),
    ]
    for count in (400, 352, 300, 256):
        tokens = max(1, round(count * scale))
        cases.append(dict(name=f"c{count}", cameras=2, tokens=tokens, text=text))
        cases.append(dict(name=f"c{count}_lean", cameras=2, tokens=tokens, text=TEXT_VALID))
    cases.append(dict(name="fastv768", cameras=3, tokens=3 * n, text=TEXT_VALID, fastv=3 * n // 2))
    cases.append(dict(name="fastv512", cameras=2, tokens=2 * n, text=TEXT_VALID, fastv=n))
    return cases


def _timed(fn, iters: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append((time.perf_counter() - start) * 1e3)
    return times


def run_case(config, params, case, iters, warmup, key):
    """Times encode, sample and both together for one case; returns a result row."""
    rng = np.random.default_rng(0)
    size = config.vision.image_size
    cameras = config.cameras[: case["cameras"]]
    images = {
        name: jnp.asarray(rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8))
        for name in cameras
    }
    camera_mask = np.ones((1, len(cameras)), bool)
    camera_mask[0, len(cameras) - case.get("masked_cameras", 0) :] = False
    camera_mask = jnp.asarray(camera_mask)
    total = len(cameras) * config.tokens_per_camera
    # stand-in for a compressor: an evenly spread subset with the original patch ids
    index = np.round(np.linspace(0, total - 1, case["tokens"])).astype(np.int32)
    positions = None if case["tokens"] == total else jnp.asarray(index[None])
    text_tokens = np.zeros((1, case["text"]), np.int32)
    text_tokens[0, :TEXT_VALID] = rng.integers(1, config.vocab_size, TEXT_VALID)
    text_mask = jnp.asarray(text_tokens != 0)
    text_tokens = jnp.asarray(text_tokens)
    layer = min(2, config.depth - 1)  # FastV's K=2 (the tiny config has only 2 layers)
    prune = models.FastVPrune(layer=layer, keep=case["fastv"]) if "fastv" in case else None

    def select(tokens):
        image_tokens, image_mask = models.concat_cameras(tokens, camera_mask)
        if positions is None:
            return image_tokens, image_mask
        return image_tokens[:, index], image_mask[:, index]

    select = jax.jit(select)

    def encode():
        return select(models.encode_images(config, params, images))

    image_tokens, image_mask = encode()

    def sample(image_tokens=image_tokens, image_mask=image_mask):
        return models.sample_actions(
            config, params, image_tokens, image_mask, positions, text_tokens, text_mask, key,
            prune=prune,
        )  # fmt: skip

    def end_to_end():
        return sample(*encode())

    start = time.perf_counter()
    jax.block_until_ready(end_to_end())
    first_ms = (time.perf_counter() - start) * 1e3
    e2e = _timed(end_to_end, iters, warmup)
    enc = _timed(encode, iters, warmup)
    smp = _timed(sample, iters, warmup)
    return dict(
        case=case["name"],
        cameras=len(cameras),
        image_tokens=case["tokens"],
        valid_image_tokens=int(image_mask.sum()),
        text_len=case["text"],
        prefix_len=case["tokens"] + case["text"],
        fastv_keep=None if prune is None else prune.keep,
        fastv_layer=None if prune is None else prune.layer,
        first_call_ms=first_ms,
        e2e_median_ms=float(np.median(e2e)),
        e2e_p10_ms=float(np.percentile(e2e, 10)),
        e2e_p90_ms=float(np.percentile(e2e, 90)),
        encode_median_ms=float(np.median(enc)),
        sample_median_ms=float(np.median(smp)),
        iters=iters,
    )


def _markdown(meta, rows) -> str:
    lines = [
        f"# pi0.5 latency ({meta['config']}, batch 1, {meta['dtype']}, {meta['num_steps']} steps)",
        "",
        f"- command: `{meta['command']}`",
        f"- commit: {meta['commit']}",
        f"- device: {meta['device']}",
        f"- date: {meta['date']}",
        "",
        "| case | cameras | image tokens | text | prefix | FastV keep | e2e median ms | p10 | p90 "
        "| encode ms | sample ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['cameras']} | {r['image_tokens']} | {r['text_len']} | "
            f"{r['prefix_len']} | {r['fastv_keep'] or ''} | {r['e2e_median_ms']:.2f} | "
            f"{r['e2e_p10_ms']:.2f} | {r['e2e_p90_ms']:.2f} | {r['encode_median_ms']:.2f} | "
            f"{r['sample_median_ms']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="tiny config (CPU smoke test)")
    parser.add_argument("--cases", default="", help="comma-separated case names (default all)")
    parser.add_argument("--iters", type=int, default=30, help="timed calls per case (>= 20)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=10, help="action horizon (pi05_libero 10)")
    parser.add_argument("--out", default="experiments/results", help="output directory")
    parser.add_argument("--tag", default="", help="suffix of the output file names")
    args = parser.parse_args(argv)

    if args.small:
        config = models.get_config("tiny")
    else:
        config = models.get_config("pi05").replace(action_horizon=args.horizon)
    cases = make_cases(config)
    if args.cases:
        wanted = args.cases.split(",")
        unknown = sorted(set(wanted) - {c["name"] for c in cases})
        if unknown:
            raise SystemExit(f"unknown cases {unknown}; known: {[c['name'] for c in cases]}")
        cases = [c for c in cases if c["name"] in wanted]

    key = jax.random.key(0)
    dtype = jnp.dtype(config.dtype)
    start = time.perf_counter()
    init = jax.jit(lambda k: jax.tree.map(lambda p: p.astype(dtype), models.init_params(config, k)))
    params = jax.block_until_ready(init(key))
    print(f"init {config.name}: {models.count_params(params):,} params in "
          f"{time.perf_counter() - start:.1f}s", flush=True)  # fmt: skip

    rows = []
    for case in cases:
        row = run_case(config, params, case, args.iters, args.warmup, key)
        rows.append(row)
        print(json.dumps(row), flush=True)

    device = jax.devices()[0]
    meta = dict(
        command="python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])]),
        commit=git_commit(),
        device=f"{device.platform}: {device.device_kind} ({platform.node()})",
        date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        config=config.name,
        dtype=config.dtype,
        num_steps=config.num_steps,
        action_horizon=config.action_horizon,
        jax=jax.__version__,
    )
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = ("bench_model_small" if args.small else "bench_model") + (
        f"_{args.tag}" if args.tag else ""
    )
    (out / f"{stem}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    (out / f"{stem}.md").write_text(_markdown(meta, rows))
    print(_markdown(meta, rows))


if __name__ == "__main__":
    main()
