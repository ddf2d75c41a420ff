"""What Real-Time Chunking costs: the model call with and without RTC's guidance, side by side.

Issue 37 item 4: RTC adds one backward pass of the action expert to each Euler step (docs/rtc.md;
PI report 97 ms against 76 ms for plain pi0.5, +28 %). This times `models.sample_actions` on a
compressor-free lean layout (the two cameras' image tokens and the prompt), batch 1, blocked on
the result, plain and guided (``RTCGuidance`` with ``d = --delay`` frozen actions and the
execution horizon ``--execute``), the two calls taken in turn so that a drift of the machine's
speed falls on both alike. The prefix pass is the same in both; the difference is the guidance.

Models: ``policy_cpu`` (the shipped checkpoint, fp32, the fast runtime) and ``pi05_libero``
(pi0.5-sized random weights in ``--dtype``; speed does not depend on them).

Usage::

    python experiments/bench_rtc.py --model policy_cpu --iters 40
    python experiments/bench_rtc.py --model pi05_libero --iters 3 --dtype bfloat16

Writes ``bench_rtc_<model>_<device>.{json,md}`` under ``--out`` with command, commit, device and
date.
"""

from __future__ import annotations

import argparse
import functools
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_latency import load_policy  # noqa: E402
from common import device_tag, provenance, write_results  # noqa: E402

from depthcache_jax import models  # noqa: E402


def make_calls(config, params, delay: int, execute: int):
    """``(plain(key), guided(key), previous chunk [1, H, A])``: jitted sample_actions on fixed
    random image tokens of the two cameras and a 20-token prompt; the guided call inpaints onto
    the fixed previous chunk."""
    cameras, width = 2, config.width
    tokens = config.tokens_per_camera * cameras
    image = jax.random.normal(jax.random.key(1), (1, tokens, width), jnp.float32)
    image_mask = jnp.ones((1, tokens), bool)
    text = jnp.ones((1, 20), jnp.int32)
    text_mask = jnp.ones((1, 20), bool)
    prev = jax.random.uniform(jax.random.key(2), (1, config.action_horizon, config.action_dim))
    guidance = models.RTCGuidance(
        prev, delay=jnp.int32(delay), execution_horizon=jnp.int32(execute)
    )

    def call(weights, key, rtc=None):
        actions, _ = models.sample_actions(
            config, weights, image, image_mask, None, text, text_mask, key, rtc=rtc
        )
        return actions

    # The weights are arguments, not constants of the program (a closure would copy them in).
    plain, guided = jax.jit(call), jax.jit(lambda weights, key: call(weights, key, guidance))
    return functools.partial(plain, params), functools.partial(guided, params), prev


def interleave(plain, guided, iters: int) -> dict:
    """Medians (ms) of ``iters`` blocked calls of each, taken in turn after one warm call each."""
    times = {"plain": [], "rtc": []}
    for fn in (plain, guided):
        jax.block_until_ready(fn(jax.random.key(0)))  # compile and warm
    for index in range(iters):
        key = jax.random.key(index + 1)
        for name, fn in (("plain", plain), ("rtc", guided)):
            start = time.perf_counter()
            jax.block_until_ready(fn(key))
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: float(np.median(ms)) for name, ms in times.items()} | {"samples": times}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", choices=("policy_cpu", "pi05_libero", "tiny"), default="policy_cpu"
    )
    parser.add_argument("--dtype", default="bfloat16", help="pi05_libero / tiny weights")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--delay", type=int, default=4, help="RTC's d (frozen actions)")
    parser.add_argument("--execute", type=int, default=5, help="RTC's execution horizon s")
    parser.add_argument("--note", default="", help="a line on the conditions (e.g. a quiet CPU)")
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    args = parser.parse_args(argv)
    model, params, weights, _ = load_policy(args.model, "pick_place", 0, args.dtype)
    model = model.replace(cameras=model.cameras[:2], runtime="fast")
    runtime_params = jax.block_until_ready(models.prepare_params(model, params))
    del params
    plain, guided, _ = make_calls(model, runtime_params, args.delay, args.execute)
    medians = interleave(plain, guided, args.iters)
    result = provenance() | {
        "model": args.model,
        "weights": weights,
        "num_steps": model.num_steps,
        "horizon": model.action_horizon,
        "delay": args.delay,
        "execute": args.execute,
        "iters": args.iters,
        "note": args.note,
        **medians,
        "overhead": medians["rtc"] / medians["plain"] - 1.0,
    }
    lines = [
        f"# RTC's cost: {args.model}, plain vs guided sample_actions, batch 1",
        "",
        *(f"- {k}: `{result[k]}`" for k in ("command", "commit", "device", "date", "jax")),
        f"- weights: {weights}; {model.num_steps} Euler steps, H = {model.action_horizon}, "
        f"d = {args.delay}, s = {args.execute}; two cameras' {2 * model.tokens_per_camera} "
        "image tokens and a 20-token prompt; the calls taken in turn, medians of "
        f"{args.iters} each",
        *([f"- note: {args.note}"] if args.note else []),
        "",
        "| call | ms (median) |",
        "|---|---|",
        f"| plain | {medians['plain']:.2f} |",
        f"| RTC | {medians['rtc']:.2f} |",
        "",
        f"RTC costs {100 * result['overhead']:+.0f} % over plain sampling (PI report +28 % for "
        "pi0.5 on their GPU).",
    ]
    stem = os.path.join(args.out, f"bench_rtc_{args.model}_{device_tag()}")
    write_results(stem, result, lines)
    return result


if __name__ == "__main__":
    main()
