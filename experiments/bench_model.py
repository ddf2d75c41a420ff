"""pi0.5's model call split into its parts, against the card's limit, fast vs reference runtime.

Random pi0.5-sized weights drawn on the device in bf16 (`models.random_params`: every layer live,
the adaptive norms included; ``--model policy_cpu``: the CPU preset in the fp32 it trains and runs
in, without openpi's 3-camera layout), batch 1. For each layout and horizon it times, on the fast
runtime (`models.fast`, the default of `encode_images` / `sample_actions`, weights laid out once by
`prepare_params`) and on the reference runtime (the linen modules with openpi's scans):

- ``encode``: SigLIP + projector over the layout's cameras;
- ``prefix``: the prefix expert over the prefix of length L (fills the K/V cache, computes the
  text→image attention the compressor reads);
- ``step``: one Euler step (one action-expert pass over the cache); fast also ``modulations``
  (the ten time conditions and every adaRMS modulation, computed once per call);
- ``e2e``: `encode_images` + `sample_actions` as a robot calls them (blocked on the result).

Each part reports the blocked latency of one call (median of ``--iters``: what a caller sees,
host dispatch included) and its device time (``--iters`` calls issued back to back and blocked
once: the host runs ahead, so this is the GPU's time per call), its compile time, and the limit:
max(FLOPs / 800 TFLOP/s, bytes / 3.35 TB/s) from the weights and caches it must read (issue 11's
H100 numbers), and measured / limit. Layouts: ``fixed968`` (openpi: 3 × 256 image tokens, right
wrist masked, 200 text slots), ``lean532`` (2 cameras, 20 prompt tokens), ``c320`` / ``c276`` (a
compressor's 300 / 256 of the 512 tokens with their original position ids, 20 prompt tokens).
Horizons 10 (pi05_libero) and 50 (pi05). Fast and reference outputs are compared on the same
inputs (relative error of actions and attention).

Phases run in order of importance and stop at ``--budget-s`` (the rest is listed as not run);
results are rewritten after every row, so a run cut short keeps what it measured.

Usage::

    JAX_PLATFORMS=cuda python experiments/bench_model.py --budget-s 200   # GPU, pi05
    python experiments/bench_model.py --model policy_cpu --budget-s 300  # CPU, the trained preset
    python experiments/bench_model.py --small                            # CPU smoke, tiny config

Writes ``bench_model[_policy_cpu|_small]_<device>.{json,md}`` under ``--out`` (default experiments/results/)
with the command, commit, device and date.
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from common import device_tag, provenance  # noqa: E402

from depthcache_jax import models  # noqa: E402
from depthcache_jax.models import fast, pi05  # noqa: E402

PEAK_FLOPS = 800e12  # H100 bf16, measured (issue 11)
PEAK_BYTES = 3.35e12  # H100 HBM3
TEXT_VALID = 20  # a LIBERO-like prompt: ~20 valid tokens of openpi's 200 slots

# ---- the limit --------------------------------------------------------------------------------


def _matmul_params(expert: models.GemmaConfig) -> int:
    heads, kv, head_dim, width = (
        expert.num_heads,
        expert.num_kv_heads,
        expert.head_dim,
        expert.width,
    )
    return expert.depth * (
        2 * heads * head_dim * width + 2 * kv * head_dim * width + 3 * width * expert.mlp_dim
    )


def limits(config: models.ModelConfig, cameras: int, length: int, horizon: int) -> dict:
    """FLOPs, bytes and the limit (ms) of each part, from the config (bf16: 2 bytes a weight)."""
    v = config.vision
    patches = v.num_patches
    vision_params = v.depth * (4 * v.width**2 + 2 * v.width * v.mlp_dim)
    vision_params += v.patch_size**2 * 3 * v.width + v.width * config.width
    heads_dim = config.prefix_expert.num_heads * config.prefix_expert.head_dim
    kv_bytes_per_token = (
        config.depth * 2 * config.prefix_expert.num_kv_heads * config.prefix_expert.head_dim * 2
    )
    prefix_params = _matmul_params(config.prefix_expert)
    action_params = _matmul_params(config.action_expert)
    width1 = config.action_expert.width
    ada_params = (2 * config.depth + 1) * width1 * 3 * width1
    parts = {
        "encode": (
            cameras * (2 * patches * vision_params + v.depth * 4 * patches**2 * v.width),
            2 * vision_params,
        ),
        "prefix": (
            2 * length * prefix_params + config.depth * 4 * length**2 * heads_dim,
            2 * prefix_params + length * kv_bytes_per_token,
        ),
        "modulations": (2 * config.num_steps * ada_params, 2 * ada_params),
        "step": (
            2 * horizon * action_params
            + config.depth * 4 * horizon * (length + horizon) * heads_dim,
            2 * action_params + length * kv_bytes_per_token,
        ),
    }
    out = {}
    for name, (flops, nbytes) in parts.items():
        out[name] = {
            "flops": float(flops),
            "bytes": float(nbytes),
            "limit_ms": 1e3 * max(flops / PEAK_FLOPS, nbytes / PEAK_BYTES),
            "bound": "compute" if flops / PEAK_FLOPS > nbytes / PEAK_BYTES else "memory",
        }
    call = out["encode"]["limit_ms"] + out["prefix"]["limit_ms"] + out["modulations"]["limit_ms"]
    out["e2e"] = {"limit_ms": call + config.num_steps * out["step"]["limit_ms"]}
    return out


# ---- timing -----------------------------------------------------------------------------------

COMPILE_SECONDS = [0.0]


def _on_event(event: str, duration: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILE_SECONDS[0] += duration


jax.monitoring.register_event_duration_secs_listener(_on_event)


def measure(fn, iters: int, warmup: int = 2) -> dict:
    """First call (trace + compile + run), blocked latency and pipelined device time of ``fn()``."""
    compiled_before = COMPILE_SECONDS[0]
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first_s = time.perf_counter() - start
    compile_s = COMPILE_SECONDS[0] - compiled_before
    for _ in range(warmup):
        jax.block_until_ready(fn())
    blocked = []
    for _ in range(iters):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        blocked.append((time.perf_counter() - start) * 1e3)
    pipelined = []
    for _ in range(3):
        start = time.perf_counter()
        outs = [fn() for _ in range(iters)]
        jax.block_until_ready(outs)
        pipelined.append((time.perf_counter() - start) * 1e3 / iters)
        del outs
    return out, {
        "latency_ms": float(np.median(blocked)),
        "latency_p10_ms": float(np.percentile(blocked, 10)),
        "latency_p90_ms": float(np.percentile(blocked, 90)),
        "device_ms": float(np.min(pipelined)),
        "first_call_s": first_s,
        "compile_s": compile_s,
    }


# ---- inputs -----------------------------------------------------------------------------------

#: ``--model``: the config and the dtype it is timed in (policy_cpu in the fp32 it trains and
#: runs in on the CPU; random weights: latency does not depend on their values).
MODELS = {"pi05_libero": "bfloat16", "policy_cpu": "float32", "tiny": "bfloat16"}
STEMS = {"pi05_libero": "", "policy_cpu": "policy_cpu_", "tiny": "small_"}

LAYOUTS = {
    "fixed968": dict(cameras=3, masked=1, tokens=768, text=200),
    "lean532": dict(cameras=2, masked=0, tokens=512, text=TEXT_VALID),
    "c320": dict(cameras=2, masked=0, tokens=300, text=TEXT_VALID),
    "c276": dict(cameras=2, masked=0, tokens=256, text=TEXT_VALID),
}


def scaled_layout(config: models.ModelConfig, name: str) -> dict:
    """A layout at ``config``'s size (the tiny config has 16 tokens a camera and 48 text slots)."""
    layout = dict(LAYOUTS[name])
    scale = config.tokens_per_camera / 256
    layout["tokens"] = max(1, round(layout["tokens"] * scale))
    layout["text"] = min(layout["text"], config.max_token_len)
    layout["valid_text"] = min(TEXT_VALID, layout["text"])
    layout["length"] = layout["tokens"] + layout["text"]
    return layout


def make_inputs(config: models.ModelConfig, layout: dict, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    size = config.vision.image_size
    cameras = config.cameras[: layout["cameras"]]
    images = {
        name: jnp.asarray(rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8))
        for name in cameras
    }
    camera_mask = np.ones((1, len(cameras)), bool)
    camera_mask[0, len(cameras) - layout["masked"] :] = False
    total = len(cameras) * config.tokens_per_camera
    index = np.round(np.linspace(0, total - 1, layout["tokens"])).astype(np.int32)
    text_tokens = np.zeros((1, layout["text"]), np.int32)
    text_tokens[0, : layout["valid_text"]] = rng.integers(
        1, config.vocab_size, layout["valid_text"]
    )
    noise = rng.normal(size=(1, config.action_horizon, config.action_dim)).astype(np.float32)
    return dict(
        images=images,
        camera_mask=jnp.asarray(camera_mask),
        index=None if layout["tokens"] == total else jnp.asarray(index),
        text_tokens=jnp.asarray(text_tokens),
        text_mask=jnp.asarray(text_tokens != 0),
        noise=jnp.asarray(noise),
    )


@functools.partial(jax.jit, static_argnums=0)
def _select(has_index, tokens, camera_mask, index):
    image_tokens, image_mask = models.concat_cameras(tokens, camera_mask)
    if not has_index:
        return image_tokens, image_mask, None
    return image_tokens[:, index], image_mask[:, index], index[None].astype(jnp.int32)


def encode(config, params, inputs):
    tokens = models.encode_images(config, params, inputs["images"])
    return _select(inputs["index"] is not None, tokens, inputs["camera_mask"], inputs["index"])


def with_noise(config: models.ModelConfig, inputs: dict, horizon: int) -> dict:
    rng = np.random.default_rng(1)
    noise = rng.normal(size=(1, horizon, config.action_dim)).astype(np.float32)
    return dict(inputs, noise=jnp.asarray(noise))


# ---- the benchmark ----------------------------------------------------------------------------


class Bench:
    """Rows of measurements, rewritten to JSON + markdown after each one."""

    def __init__(self, args, config):
        self.args, self.config = args, config
        self.rows, self.compare, self.skipped, self.setup = [], [], [], {}
        self.start = time.perf_counter()
        device = jax.devices()[0]
        slug = device_tag(device)
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        self.stem = out / f"bench_model_{STEMS[args.model]}{slug}"
        self.meta = dict(
            provenance(), config=config.name, dtype=config.dtype, num_steps=config.num_steps
        )
        self.meta["device_kind"] = device.device_kind

    def over_budget(self) -> bool:
        return time.perf_counter() - self.start > self.args.budget_s

    def add(self, row: dict) -> None:
        self.rows.append(row)
        print(json.dumps(row), flush=True)
        self.write()

    def write(self) -> None:
        data = dict(
            meta=self.meta,
            setup=self.setup,
            rows=self.rows,
            compare=self.compare,
            not_run=self.skipped,
        )
        self.stem.with_suffix(".json").write_text(json.dumps(data, indent=2))
        self.stem.with_suffix(".md").write_text(markdown(data))


def _config(base: models.ModelConfig, runtime: str, horizon: int, **changes) -> models.ModelConfig:
    return base.replace(runtime=runtime, action_horizon=horizon, **changes)


def bench_e2e(
    bench, config, params, runtime_params, layout_name, horizon, runtime, label="", **changes
):
    """encode_images + sample_actions, blocked (what a robot sees); returns the outputs."""
    layout = scaled_layout(config, layout_name)
    cfg = _config(config, runtime, horizon, **changes)
    weights = runtime_params if runtime == "fast" else params
    inputs = with_noise(config, make_inputs(config, layout), horizon)
    key = jax.random.key(0)

    def call():
        image_tokens, image_mask, positions = encode(cfg, weights, inputs)
        return models.sample_actions(
            cfg, weights, image_tokens, image_mask, positions, inputs["text_tokens"],
            inputs["text_mask"], key, noise=inputs["noise"],
        )  # fmt: skip

    out, timing = measure(call, bench.args.iters)
    image_tokens, image_mask, positions = encode(cfg, weights, inputs)
    sample = lambda: models.sample_actions(
        cfg, weights, image_tokens, image_mask, positions, inputs["text_tokens"],
        inputs["text_mask"], key, noise=inputs["noise"],
    )  # fmt: skip
    _, sample_timing = measure(sample, bench.args.iters, warmup=1)
    limit = limits(config, layout["cameras"], layout["length"], horizon)["e2e"]["limit_ms"]
    variant = ",".join([*(f"{k}={v}" for k, v in changes.items()), *([label] if label else [])])
    bench.add(
        dict(
            part="e2e",
            layout=layout_name,
            length=layout["length"],
            horizon=horizon,
            runtime=runtime + (f"[{variant}]" if variant else ""),
            **timing,
            sample_latency_ms=sample_timing["latency_ms"],
            sample_device_ms=sample_timing["device_ms"],
            limit_ms=limit,
            ratio=timing["latency_ms"] / limit,
        )  # fmt: skip
    )
    return out


def bench_split(bench, config, params, runtime_params, layout_name, horizon, runtime, parts):
    """encode / prefix / modulations / one Euler step, each jitted alone."""
    layout = scaled_layout(config, layout_name)
    cfg = _config(config, runtime, horizon)
    weights = runtime_params if runtime == "fast" else params
    inputs = with_noise(config, make_inputs(config, layout), horizon)
    lim = limits(config, layout["cameras"], layout["length"], horizon)
    image_tokens, image_mask, positions = jax.block_until_ready(encode(cfg, weights, inputs))
    layers = tuple(range(config.depth))
    args = (image_tokens, image_mask, positions, inputs["text_tokens"], inputs["text_mask"])

    def record(part, timing):
        bench.add(
            dict(
                part=part,
                layout=layout_name,
                length=layout["length"],
                horizon=horizon,
                runtime=runtime,
                **timing,
                limit_ms=lim[part]["limit_ms"],
                bound=lim[part]["bound"],
                ratio=timing["device_ms"] / lim[part]["limit_ms"],
            )  # fmt: skip
        )

    if "encode" in parts:
        _, timing = measure(
            lambda: models.encode_images(cfg, weights, inputs["images"]), bench.args.iters
        )
        record("encode", timing)
    x_t = inputs["noise"]
    if runtime == "fast":
        prefix = jax.jit(lambda w, *a: fast.prefix_pass(cfg, w, *a, None, layers, None)[:2])
        if "prefix" in parts:
            _, timing = measure(lambda: prefix(weights, *args), bench.args.iters)
            record("prefix", timing)
        if "step" in parts:
            cache, _ = prefix(weights, *args)
            mods_fn = jax.jit(lambda w: fast.modulations(cfg, w))
            mods, timing = measure(lambda: mods_fn(weights), bench.args.iters)
            record("modulations", timing)
            first = jax.tree.map(lambda m: m[0], mods)
            step = jax.jit(lambda w, c, m, x: fast.euler_step(cfg, w, c, m, x))
            _, timing = measure(lambda: step(weights, cache, first, x_t), bench.args.iters)
            record("step", timing)
    else:
        prefix = jax.jit(lambda w, *a: pi05._prefix_pass(cfg, w, *a, None, None)[:3])
        if "prefix" in parts:
            _, timing = measure(lambda: prefix(weights, *args), bench.args.iters)
            record("prefix", timing)
        if "step" in parts:
            segments, _, offset = prefix(weights, *args)

            @jax.jit
            def step(w, segments, offset, x):
                v_t = pi05._suffix_velocity(cfg, w, segments, offset, x, jnp.float32(1.0))
                return pi05.euler_update(x, v_t, cfg.num_steps)

            _, timing = measure(lambda: step(weights, segments, offset, x_t), bench.args.iters)
            record("step", timing)


def compare(bench, layout_name, horizon, fast_out, reference_out):
    rel = lambda a, b: float(jnp.linalg.norm(a - b) / jnp.maximum(jnp.linalg.norm(b), 1e-30))
    row = dict(
        layout=layout_name, horizon=horizon,
        actions_rel_err=rel(fast_out[0], reference_out[0]),
        actions_max_abs=float(jnp.abs(fast_out[0] - reference_out[0]).max()),
        actions_scale=float(jnp.abs(reference_out[0]).max()),
        attention_rel_err=rel(fast_out[1], reference_out[1]),
        finite=bool(np.isfinite(np.asarray(fast_out[0])).all()),
    )  # fmt: skip
    bench.compare.append(row)
    print(json.dumps(row), flush=True)
    bench.write()


def run(bench, config, params, runtime_params):
    """The phases, most important first; each checks the budget before it starts."""
    h10, h50 = 10, 50
    phases = [
        ("e2e lean532 H10 fast+reference, outputs compared", lambda: compare(
            bench, "lean532", h10,
            bench_e2e(bench, config, params, runtime_params, "lean532", h10, "fast"),
            bench_e2e(bench, config, params, runtime_params, "lean532", h10, "reference"),
        )),
        ("split lean532 H10 fast", lambda: bench_split(bench, config, params, runtime_params, "lean532", h10, "fast", ("encode", "prefix", "step"))),
        ("split lean532 H10 reference", lambda: bench_split(bench, config, params, runtime_params, "lean532", h10, "reference", ("encode", "prefix", "step"))),
        ("e2e fixed968 H10 reference+fast, outputs compared", lambda: compare(
            bench, "fixed968", h10,
            bench_e2e(bench, config, params, runtime_params, "fixed968", h10, "fast"),
            bench_e2e(bench, config, params, runtime_params, "fixed968", h10, "reference"),
        )),
        ("split fixed968 H10 fast", lambda: bench_split(bench, config, params, runtime_params, "fixed968", h10, "fast", ("encode", "prefix", "step"))),
        ("split c320 H10 fast", lambda: bench_split(bench, config, params, runtime_params, "c320", h10, "fast", ("prefix", "step"))),
        ("split c276 H10 fast", lambda: bench_split(bench, config, params, runtime_params, "c276", h10, "fast", ("prefix", "step"))),
        ("split fixed968 H10 reference", lambda: bench_split(bench, config, params, runtime_params, "fixed968", h10, "reference", ("encode", "prefix", "step"))),
        ("split H50 fast (all layouts)", lambda: [
            bench_split(bench, config, params, runtime_params, name, h50, "fast", ("step",))
            for name, layout in LAYOUTS.items() if layout["cameras"] <= len(config.cameras)
        ]),
        ("e2e lean532 H50 fast+reference, outputs compared", lambda: compare(
            bench, "lean532", h50,
            bench_e2e(bench, config, params, runtime_params, "lean532", h50, "fast"),
            bench_e2e(bench, config, params, runtime_params, "lean532", h50, "reference"),
        )),
        ("e2e c320/c276 H10 fast", lambda: [
            bench_e2e(bench, config, params, runtime_params, name, h10, "fast") for name in ("c320", "c276")
        ]),
        ("variant: lean532 H10 fast, Euler loop unrolled", lambda: bench_e2e(
            bench, config, params, runtime_params, "lean532", h10, "fast", euler_loop="unrolled")),
        ("variant: lean532 H10 fast, explicit-softmax attention", lambda: bench_e2e(
            bench, config, params, runtime_params, "lean532", h10, "fast", attention_impl="xla")),
        ("variant: lean532 H10 fast on the openpi tree (no prepare_params)", lambda: bench_e2e(
            bench, config, params, params, "lean532", h10, "fast", label="openpi tree")),
        ("split c320/c276 H10 reference", lambda: [
            bench_split(bench, config, params, runtime_params, name, h10, "reference", ("prefix", "step"))
            for name in ("c320", "c276")
        ]),
        ("split H50 reference lean532", lambda: bench_split(bench, config, params, runtime_params, "lean532", h50, "reference", ("step",))),
    ]  # fmt: skip
    cameras = len(config.cameras)
    for number, (name, phase) in enumerate(phases):
        if "fixed968" in name and cameras < LAYOUTS["fixed968"]["cameras"]:
            bench.skipped.append(f"{name}: openpi's layout needs 3 cameras, {config.name} has 2")
            continue
        if bench.over_budget() or (bench.args.phases and number >= bench.args.phases):
            bench.skipped.append(name)
            print(f"[budget] skipped: {name}", flush=True)
            continue
        print(f"[{time.perf_counter() - bench.start:6.1f}s] {name}", flush=True)
        try:
            phase()
        except Exception as error:  # noqa: BLE001 - record and go on: a partial table beats none
            bench.skipped.append(f"{name}: FAILED {type(error).__name__}: {str(error)[:300]}")
            print(f"FAILED {name}: {error!r}", flush=True)
    bench.write()


# ---- report -----------------------------------------------------------------------------------


def markdown(data: dict) -> str:
    meta = data["meta"]
    lines = [
        f"# pi0.5 model call, split ({meta['config']}, batch 1, {meta['dtype']}, "
        f"{meta['num_steps']} Euler steps)",
        "",
        *(
            f"- {k}: `{meta[k]}`"
            for k in ("command", "commit", "device", "device_kind", "date", "jax")
        ),
        f"- limit: max(FLOPs / {PEAK_FLOPS / 1e12:.0f} TFLOP/s, bytes / {PEAK_BYTES / 1e12:.2f} TB/s) "
        "(issue 11's H100 numbers); ratio = measured / limit",
        "- latency: median blocked call (host dispatch included); device: calls issued back to back, "
        "time per call (the GPU's own time when the host keeps ahead)",
        "",
    ]
    if data["setup"]:
        lines += ["Setup: " + ", ".join(f"{k} {v:.1f} s" for k, v in data["setup"].items()), ""]
    e2e = [r for r in data["rows"] if r["part"] == "e2e"]
    if e2e:
        lines += [
            "## End to end: encode_images + sample_actions",
            "",
            "| layout | L | H | runtime | latency ms | p10 | p90 | device ms | sample ms | limit ms | ratio | compile s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in e2e:
            lines.append(
                f"| {r['layout']} | {r['length']} | {r['horizon']} | {r['runtime']} | "
                f"{r['latency_ms']:.2f} | {r['latency_p10_ms']:.2f} | {r['latency_p90_ms']:.2f} | "
                f"{r['device_ms']:.2f} | {r['sample_latency_ms']:.2f} | {r['limit_ms']:.3g} | "
                f"{r['ratio']:.1f} | {r['compile_s']:.1f} |"
            )
        lines.append("")
    split = [r for r in data["rows"] if r["part"] != "e2e"]
    if split:
        lines += [
            "## Split (each part jitted alone)",
            "",
            "| part | layout | L | H | runtime | device ms | latency ms | limit ms | bound | ratio | compile s |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in split:
            lines.append(
                f"| {r['part']} | {r['layout']} | {r['length']} | {r['horizon']} | {r['runtime']} | "
                f"{r['device_ms']:.3f} | {r['latency_ms']:.3f} | {r['limit_ms']:.3g} | {r['bound']} | "
                f"{r['ratio']:.1f} | {r['compile_s']:.1f} |"
            )
        lines.append("")
    lines += summary(data)
    if data["compare"]:
        lines += [
            f"## Fast vs reference outputs (same inputs, random {meta['config']} weights in "
            f"{meta['dtype']})",
            "",
            "| layout | H | actions rel. error | max abs | max |actions| | attention rel. error | finite |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in data["compare"]:
            lines.append(
                f"| {r['layout']} | {r['horizon']} | {r['actions_rel_err']:.2e} | "
                f"{r['actions_max_abs']:.3g} | {r['actions_scale']:.3g} | "
                f"{r['attention_rel_err']:.2e} | {r['finite']} |"
            )
        lines.append("")
    lines += targets(data)
    if data["not_run"]:
        lines += ["## Not run", "", *(f"- {name}" for name in data["not_run"]), ""]
    return "\n".join(lines)


def summary(data: dict) -> list[str]:
    """Where a call's time goes: encode + prefix + modulations + S × step (device ms)."""
    parts = {}
    for r in data["rows"]:
        if r["part"] != "e2e":
            parts.setdefault((r["layout"], r["length"], r["horizon"], r["runtime"]), {})[
                r["part"]
            ] = r
    if not parts:
        return []
    steps = data["meta"]["num_steps"]
    lines = [
        "## Where the time goes (device ms; encode and prefix from the H10 rows)",
        "",
        f"| layout | L | H | runtime | encode | prefix | modulations | step | {steps} × step "
        "| sum | limit of the sum | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    fmt = lambda r: "" if r is None else f"{r['device_ms']:.3f}"
    for (layout, length, horizon, runtime), row in parts.items():
        if "step" not in row:
            continue
        base = parts.get((layout, length, 10, runtime), {})
        encode, prefix = (
            row.get("encode", base.get("encode")),
            row.get("prefix", base.get("prefix")),
        )
        mods, step = row.get("modulations"), row["step"]
        pieces = [r for r in (encode, prefix, mods) if r is not None]
        total = sum(r["device_ms"] for r in pieces) + steps * step["device_ms"]
        limit = sum(r["limit_ms"] for r in pieces) + steps * step["limit_ms"]
        lines.append(
            f"| {layout} | {length} | {horizon} | {runtime} | {fmt(encode)} | {fmt(prefix)} | "
            f"{fmt(mods)} | {fmt(step)} | {steps * step['device_ms']:.3f} | {total:.3f} | "
            f"{limit:.3g} | {total / limit:.1f} |"
        )
    return lines + [""]


def targets(data: dict) -> list[str]:
    """Issue 11's model targets (a benchmark reports them; no timed test)."""
    lines = ["## Targets (issue 11, one H100, batch 1)", ""]
    if data["meta"]["config"] != "pi05" or "gpu" not in data["meta"]["device"]:
        return lines + ["Not evaluated: the targets are for pi0.5 on a GPU.", ""]
    call = [
        r
        for r in data["rows"]
        if r["part"] == "e2e"
        and r["layout"] == "lean532"
        and r["horizon"] == 10
        and r["runtime"] == "fast"
    ]
    step = [
        r
        for r in data["rows"]
        if r["part"] == "step"
        and r["layout"] == "lean532"
        and r["horizon"] == 10
        and r["runtime"] == "fast"
    ]
    if call:
        ms = call[0]["latency_ms"]
        lines.append(
            f"- model call at 512 image tokens ≤ 12 ms: {ms:.2f} ms ({'met' if ms <= 12 else 'NOT met'})"
        )
    if step:
        ms = step[0]["device_ms"]
        lines.append(
            f"- per Euler step ≤ 0.5 ms: {ms:.3f} ms device time ({'met' if ms <= 0.5 else 'NOT met'})"
        )
    return lines + [""]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=MODELS, default="pi05_libero")
    parser.add_argument("--small", action="store_true", help="= --model tiny (CPU smoke test)")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--budget-s", type=float, default=200.0, help="start no phase after this")
    parser.add_argument("--phases", type=int, default=0, help="run only the first N phases")
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    args = parser.parse_args(argv)

    args.model = "tiny" if args.small else args.model
    config = models.get_config(args.model).replace(dtype=MODELS[args.model])
    if args.model == "tiny":
        args.iters = min(args.iters, 3)
    bench = Bench(args, config)
    start = time.perf_counter()
    params = models.random_params(config, jax.random.key(0), config.dtype)
    params = jax.block_until_ready(params)
    bench.setup["random_params_s"] = time.perf_counter() - start
    start = time.perf_counter()
    runtime_params = jax.block_until_ready(models.prepare_params(config, params))
    bench.setup["prepare_params_s"] = time.perf_counter() - start
    print(f"{config.name}: {models.count_params(params):,} params; setup {bench.setup}", flush=True)
    run(bench, config, params, runtime_params)
    print(
        markdown(
            dict(
                meta=bench.meta,
                setup=bench.setup,
                rows=bench.rows,
                compare=bench.compare,
                not_run=bench.skipped,
            )
        )
    )


if __name__ == "__main__":
    main()
