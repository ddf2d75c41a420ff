"""End to end, side by side in one run: openpi's layout, the lean layout and every compressor.

The pi0.5 closed loop on the MJX tabletop task through the bucketed deployment loop's pieces
(`depthcache_jax.deploy`: ``observe`` = render both cameras + SigLIP, ``compress``, the host read
of the token count, ``select_bucket``, ``act_compact`` = compact into the bucket + `sample_actions`,
``finish`` = MJX + book-keeping; the step mirrors `deploy.deploy_step` with one timer per piece).
pi0.5-sized random weights in bf16 (`models.random_params`; latency does not depend on the
weights), batch 1, horizon 10 (pi05_libero), 5 of 10 actions executed per call. Rows:

- ``openpi``: openpi's fixed layout on the reference runtime (the linen modules with openpi's
  scans): 3 × 256 image slots with the right wrist a zero image encoded and masked (as openpi's
  LIBERO client sends it), 200 text slots, openpi's cumsum positions, no bucketing;
- ``lean``: the identity compressor on the fast runtime (`models.fast`, weights laid out once by
  `prepare_params`): two cameras, only the prompt's valid text tokens;
- every compressor (``depthcache``, ``fastv``, ``tome_uniform``, ``random``, ``pool2x2``) on the
  fast runtime at its own default retention ρ (the baselines at ``--retention`` when given).

With random weights the model's actions are noise, the arm jitters and DepthCache's eq. (4)
re-initializes every few calls (it treats the motion as the target moving), so by default the
executed actions come from the task's scripted expert (``--driver expert``): the scene then moves
as under a competent policy, while the model still runs every call on the compressor's tokens, its
attention feeds the compressor and its timings are what is reported. ``--driver model`` executes
the model's own (random) actions.

Per row: image tokens per call, ρ, medians (over calls that compiled nothing) of the compressor
step, the host read, the model call and the whole control step (render + encode + compressor +
read + model + MJX); policy = compressor + read + model; speedup = a baseline's policy time / the
row's, over both baselines. The Amdahl bound is the speedup a free compressor at the row's ρ would
give on the fast runtime: baseline policy / (a + b·ρN), with ``a + b·tokens`` the fast model call
fitted over the buckets measured in this run; achieved fraction = speedup / bound.

Run (GPU machine)::

    JAX_PLATFORMS=cuda python experiments/bench_latency.py --calls 24 --budget-s 240

The trained CPU policy (``--model policy_cpu``: the shipped checkpoint in fp32 at its 64² renders,
its own actions executed, no ``openpi`` row: that layout needs a third camera), the baselines at
DepthCache's ρ and the rows' calls interleaved against the CPU's drift::

    python experiments/bench_latency.py --model policy_cpu --calls 96 --retention 0.63 --interleave

CPU smoke run (tiny model, 32² renders)::

    python experiments/bench_latency.py --small

Writes ``bench_latency_<device>[_policy_cpu|_small].{json,md}`` under ``--out`` (command, commit,
device, date), rewritten after every row.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import pathlib
import sys
import time

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import device_tag, provenance  # noqa: E402

from depthcache_jax import compressors, deploy, models, progress, rollout, sim  # noqa: E402
from depthcache_jax.cli import fit_compressor, resolve_loop  # noqa: E402
from depthcache_jax.compact import make_buckets, select_bucket  # noqa: E402
from depthcache_jax.overrides import parse_overrides  # noqa: E402

COMPRESSORS = ("depthcache", "fastv", "tome_uniform", "random", "pool2x2")


@dataclasses.dataclass
class Row:
    """One row's loop config, weights and model-call function."""

    name: str
    cfg: rollout.LoopConfig
    weights: object
    text: tuple
    act: object  # (loop, reduced, bucket) -> (chunk, attention, kept, used)
    bucketed: bool = True
    slots: int | None = None  # image slots the model runs on when not bucketed


# ---- openpi's fixed layout ----------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=(0, 1))
def _openpi_act(cfg, model3, params, text, reduced, zero_camera, key):
    """openpi's model call: the two real cameras' 512 tokens + a masked zero camera's 256 (encoded,
    as openpi encodes every camera), 200 text slots, cumsum positions, the reference runtime."""
    extra = models.encode_images(model3, params, {model3.cameras[2]: zero_camera})[0]
    tokens = jnp.concatenate([reduced.tokens[None].astype(extra.dtype), extra], axis=1)
    mask = jnp.concatenate([reduced.mask[None], jnp.zeros(extra.shape[:2], bool)], axis=1)
    text_tokens, text_mask = text
    actions, attention = models.sample_actions(
        model3, params, tokens, mask, None, text_tokens[None], text_mask[None], key
    )
    num = cfg.num_tokens
    chunk = actions[0, :, : rollout.SIM_ACTION_DIM].astype(jnp.float32)
    return chunk, attention[0, :num], reduced.mask, reduced.mask.sum().astype(jnp.int32)


def parse_row(name: str) -> tuple[str, dict]:
    """``"depthcache[aux_reuse=4]"`` → ``("depthcache", {"aux_reuse": 4})``: a registry name with
    config changes (`overrides.parse_overrides`; several joined by ``+`` in the brackets), so one
    run can time a compressor at its defaults and with a switch, interleaved, as separate rows."""
    base, bracket, rest = name.partition("[")
    if not bracket:
        return name, {}
    if not rest.endswith("]"):
        raise SystemExit(f"--compressors: expected NAME[FIELD=VALUE,...], got {name!r}")
    return base, parse_overrides([item for item in rest[:-1].split("+") if item])


# ---- the loop -----------------------------------------------------------------------------------


def control_step(row: Row, loop, buckets, driver_fn, stats: dict):
    """One model call, `deploy.deploy_step`'s pieces with a timer each; returns the next loop."""
    compiles = deploy.BACKEND_COMPILES["count"]
    start = time.perf_counter()
    frame, _, carrying = jax.block_until_ready(deploy.observe(row.cfg, row.weights, loop))
    observed = time.perf_counter()
    reduced, state = jax.block_until_ready(deploy.compress(row.cfg, loop.compressor, frame))
    compressed = time.perf_counter()
    count = int(reduced.num_tokens)  # the one host sync the bucket choice needs
    read = time.perf_counter()
    bucket = select_bucket(count, buckets) if row.bucketed else row.cfg.num_tokens
    chunk, attention, kept, used = jax.block_until_ready(row.act(loop, reduced, bucket))
    acted = time.perf_counter()
    if driver_fn is not None:  # execute the expert's chunk (not timed: a stand-in policy)
        chunk = jax.block_until_ready(driver_fn(loop.env))
    physics_start = time.perf_counter()
    loop, record = jax.block_until_ready(
        deploy.finish(row.cfg, loop, state, chunk, attention, kept, used, carrying)
    )
    done = time.perf_counter()
    ms = lambda a, b: (b - a) * 1e3
    for key, value in (
        ("observe_ms", ms(start, observed)),
        ("compress_ms", ms(observed, compressed)),
        ("read_ms", ms(compressed, read)),
        ("model_ms", ms(read, acted)),
        ("physics_ms", ms(physics_start, done)),
        ("call_ms", ms(start, acted) + ms(physics_start, done)),
    ):
        stats.setdefault(key, []).append(value)
    stats.setdefault("counts", []).append(int(used))
    stats.setdefault("buckets", []).append(bucket)
    stats.setdefault("slots", []).append(bucket if row.bucketed else row.slots)
    stats.setdefault("compiled", []).append(deploy.BACKEND_COMPILES["count"] - compiles)
    return loop


def run_rows(rows: list[Row], calls: int, buckets, driver_fn, seed: int) -> list[dict]:
    """Every row's ``calls`` model calls, taken in turn (call 1 of each row, then call 2, ...),
    so that a drift of the machine's speed (another process, the clock) falls on every row alike
    rather than on whichever row ran during it; one row alone is `run_row`."""
    stats: list[dict] = [{} for _ in rows]
    loops = [deploy._init_loop(row.cfg, jax.random.key(seed)) for row in rows]
    spent, compiled = [0.0] * len(rows), [0.0] * len(rows)
    what = ", ".join(row.name for row in rows)
    # A call that compiles a new bucket takes seconds: the watchdog waits a minute at least.
    for _ in progress.track(range(calls), what, unit="call", line_s=10.0, watchdog_min_s=60.0):
        for index, row in enumerate(rows):
            start, compile_s = time.perf_counter(), deploy.BACKEND_COMPILES["seconds"]
            loops[index] = control_step(row, loops[index], buckets, driver_fn, stats[index])
            spent[index] += time.perf_counter() - start
            compiled[index] += deploy.BACKEND_COMPILES["seconds"] - compile_s
    return [
        row_result(row, s, calls, t, c)
        for row, s, t, c in zip(rows, stats, spent, compiled, strict=True)
    ]


def run_row(row: Row, calls: int, buckets, driver_fn, seed: int) -> dict:
    return run_rows([row], calls, buckets, driver_fn, seed)[0]


def row_result(row: Row, stats: dict, calls: int, row_s: float, compile_s: float) -> dict:
    """One row's medians over the calls that compiled nothing, and its per-call record."""
    clean = [i for i, c in enumerate(stats["compiled"]) if c == 0]
    med = lambda key: float(np.median([stats[key][i] for i in clean])) if clean else float("nan")
    result = {
        "row": row.name,
        "runtime": row.cfg.model.runtime,
        "tokens_mean": float(np.mean(stats["counts"])),
        "slots_mean": float(np.mean(stats["slots"])),
        "retention": float(np.mean(stats["counts"])) / row.cfg.num_tokens,
        "buckets": sorted(set(stats["buckets"])),
        "calls": calls,
        "clean_calls": len(clean),
        **{
            key: med(key)
            for key in ("observe_ms", "compress_ms", "read_ms", "model_ms", "physics_ms", "call_ms")
        },
        "row_s": row_s,
        "compile_s": compile_s,
        "per_call_counts": stats["counts"],
        "per_call_buckets": stats["buckets"],
        "per_call_model_ms": stats["model_ms"],
        "per_call_compiled": stats["compiled"],
    }
    result["policy_ms"] = result["compress_ms"] + result["read_ms"] + result["model_ms"]
    return result


def fit_model_time(rows: list[dict]) -> tuple[float, float, dict]:
    """``model_ms ≈ a + b·bucket`` over the fast bucketed rows' non-compiling calls."""
    per_bucket: dict[int, list[float]] = {}
    for row in rows:
        if row["runtime"] != "fast" or row["row"] == "fastv":
            continue
        for bucket, value, compiled in zip(
            row["per_call_buckets"], row["per_call_model_ms"], row["per_call_compiled"], strict=True
        ):
            if not compiled:
                per_bucket.setdefault(bucket, []).append(value)
    medians = {bucket: float(np.median(v)) for bucket, v in sorted(per_bucket.items())}
    if len(medians) < 2:
        return float("nan"), float("nan"), medians
    sizes = np.array(list(medians), float)
    values = np.array(list(medians.values()))
    slope, intercept = np.polyfit(sizes, values, 1)
    return float(intercept), float(slope), medians


def summarize(rows: list[dict], num_tokens: int) -> dict:
    intercept, slope, medians = fit_model_time(rows)
    base = {r["row"]: r["policy_ms"] for r in rows if r["row"] in ("openpi", "lean")}
    base_call = {r["row"]: r["call_ms"] for r in rows if r["row"] in ("openpi", "lean")}
    for row in rows:
        for name in ("lean", "openpi"):
            row[f"speedup_vs_{name}"] = base.get(name, float("nan")) / row["policy_ms"]
            row[f"call_speedup_vs_{name}"] = base_call.get(name, float("nan")) / row["call_ms"]
            ideal = intercept + slope * row["retention"] * num_tokens
            row[f"amdahl_vs_{name}"] = base.get(name, float("nan")) / ideal
            row[f"achieved_vs_{name}"] = row[f"speedup_vs_{name}"] / row[f"amdahl_vs_{name}"]
        # The whole call when only the model shrinks: the rest (render, encoder, MJX) stays.
        lean = next((r for r in rows if r["row"] == "lean"), None)
        rest = lean["call_ms"] - lean["model_ms"] if lean else float("nan")
        ideal = intercept + slope * row["retention"] * num_tokens
        row["call_amdahl_vs_lean"] = base_call.get("lean", float("nan")) / (rest + ideal)
    return {
        "fit_intercept_ms": intercept,
        "fit_ms_per_token": slope,
        "model_ms_per_bucket": medians,
    }


def table_columns(with_openpi: bool) -> list[tuple[str, object]]:
    """``(header, row -> cell)`` of the results table; the openpi columns only with its row."""
    ms = lambda key: lambda r: f"{r[key]:.2f}"  # noqa: E731
    times = lambda key: lambda r: f"{r[key]:.2f}×"  # noqa: E731
    share = lambda key: lambda r: f"{r[key]:.0%}"  # noqa: E731
    columns = [
        ("row", lambda r: r["row"]),
        ("runtime", lambda r: r["runtime"]),
        ("tokens/call", lambda r: f"{r['tokens_mean']:.0f}"),
        ("image slots", lambda r: f"{r['slots_mean']:.0f}"),
        ("ρ", lambda r: f"{r['retention']:.2f}"),
        ("buckets", lambda r: str(r["buckets"])),
        ("observe", ms("observe_ms")),
        ("compressor", ms("compress_ms")),
        ("read", ms("read_ms")),
        ("model", ms("model_ms")),
        ("policy", ms("policy_ms")),
        ("call", ms("call_ms")),
        ("vs lean", times("speedup_vs_lean")),
        ("Amdahl vs lean", times("amdahl_vs_lean")),
        ("achieved", share("achieved_vs_lean")),
        ("call vs lean", times("call_speedup_vs_lean")),
        ("call bound", times("call_amdahl_vs_lean")),
    ]
    if with_openpi:
        columns[13:13] = [
            ("vs openpi", times("speedup_vs_openpi")),
            ("Amdahl vs openpi", times("amdahl_vs_openpi")),
            ("achieved", share("achieved_vs_openpi")),
        ]
    return columns


def markdown(info: dict) -> str:
    rows, fit = info["rows"], info["fit"]
    lines = [
        f"# End to end, side by side: {info['model']}, {info['task']}, batch 1, driver {info['driver']}",
        "",
        f"- weights: {info.get('weights', 'random')}, {info.get('dtype', 'bfloat16')}, "
        f"{'×'.join(map(str, info.get('resolution', (224, 224))))} renders",
        "",
        *(f"- {k}: `{v}`" for k, v in info["provenance"].items()),
        f"- {info['calls']} model calls per row"
        + (", the rows' calls taken in turn" if info.get("interleaved") else "")
        + "; medians over the calls that compiled nothing (ms)",
        "- observe = render both cameras + the image encoder; policy = compressor + host read + "
        "model; call = the whole control step (render + encoder, "
        "compressor, read, model, MJX); speedup = baseline policy / row policy; call bound = lean "
        "call / (lean call − lean model + a + b·ρN): the whole call if only the model shrank",
        f"- Amdahl bound: baseline policy / (a + b·ρN), the fast model call fitted over this run's "
        f"buckets: a = {fit['fit_intercept_ms']:.2f} ms, b = {fit['fit_ms_per_token'] * 1e3:.2f} µs "
        f"per image token ({', '.join(f'{k}: {v:.2f}' for k, v in fit['model_ms_per_bucket'].items())})",
        "",
    ]
    columns = table_columns(any(r["row"] == "openpi" for r in rows))
    lines += [
        "| " + " | ".join(name for name, _ in columns) + " |",
        "|" + "---|" * len(columns),
        *("| " + " | ".join(cell(r) for _, cell in columns) + " |" for r in rows),
    ]
    lines.append("")
    lines.append(
        "Row costs: "
        + ", ".join(f"{r['row']} {r['row_s']:.0f} s (compile {r['compile_s']:.0f} s)" for r in rows)
    )
    depthcache = [r for r in rows if r["row"] == "depthcache"]
    if depthcache and "gpu" in info["provenance"]["device"] and info["model"] == "pi05":
        r = depthcache[0]
        lines += [
            "",
            "Targets (issue 11): DepthCache ≥ 1.25× over lean "
            f"({r['speedup_vs_lean']:.2f}×), ≥ 2× over openpi ({r['speedup_vs_openpi']:.2f}×), "
            f"≥ 90% of its Amdahl bound ({r['achieved_vs_lean']:.0%} vs lean).",
        ]
    if info["not_run"]:
        lines += ["", "Not run: " + ", ".join(info["not_run"])]
    return "\n".join(lines) + "\n"


MODELS = ("pi05_libero", "policy_cpu", "tiny")
SUFFIX = {"pi05_libero": "", "policy_cpu": "_policy_cpu", "tiny": "_small"}


def load_policy(name: str, task: str, seed: int, dtype: str = "bfloat16"):
    """``(model config, params, weights note, render (H, W))`` for ``--model``.

    ``pi05_libero``: pi0.5-sized random weights in ``dtype`` (bf16 by default) at 224² (latency
    does not depend on the weights); ``tiny``: the tiny config in ``dtype`` at 32² (CPU smoke);
    ``policy_cpu``: the shipped trained checkpoint (`cli.resolve_loop`, as the main job loads
    it) in its fp32 at the resolution it was trained on, so the model can drive the loop itself.
    """
    if name == "policy_cpu":
        args = argparse.Namespace(
            model=name, checkpoint=None, task=task, compressors="identity", execute=None,
            sim_resolution=None, max_steps=None, seed=seed,
        )  # fmt: skip
        model, params, weights, _, base = resolve_loop(args)
        return model, params, weights, base.task.resolution
    model = models.get_config(name).replace(dtype=dtype)
    params = jax.block_until_ready(models.random_params(model, jax.random.key(seed)))
    size = 32 if name == "tiny" else model.vision.image_size
    resolution = (size, size)
    return model, params, f"random {model.dtype} weights", resolution


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--compressors", default=",".join(COMPRESSORS))
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--calls", type=int, default=24, help="model calls per row")
    parser.add_argument(
        "--driver",
        choices=("expert", "model"),
        default=None,
        help="whose actions are executed (default: the model's when its weights are trained)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget-s", type=float, default=1e9, help="start no row after this")
    parser.add_argument("--model", choices=MODELS, default="pi05_libero")
    parser.add_argument(
        "--retention",
        type=float,
        default=None,
        help="the baselines' kept share (e.g. DepthCache's measured ρ; default: their own)",
    )
    parser.add_argument("--small", action="store_true", help="= --model tiny (CPU smoke)")
    parser.add_argument(
        "--interleave",
        action="store_true",
        help="take the rows' calls in turn (a noisy CPU: drift falls on every row alike)",
    )
    parser.add_argument(
        "--dtype",
        choices=("bfloat16", "float32"),
        default="bfloat16",
        help="the random weights' dtype (pi05_libero, tiny; policy_cpu keeps its fp32)",
    )
    parser.add_argument(
        "--no-openpi",
        action="store_true",
        help="skip openpi's 3-camera reference row, so only the fast runtime's copy of the "
        "weights stays in memory (pi0.5 on a 24 GiB CPU host)",
    )
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)
    started = time.perf_counter()

    args.model = "tiny" if args.small else args.model
    if args.model == "tiny":
        args.calls = min(args.calls, 6)
    model, params, weights, resolution = load_policy(args.model, args.task, args.seed, args.dtype)
    args.driver = args.driver or ("model" if weights.startswith("trained") else "expert")
    task = sim.make(args.task, resolution=resolution)
    # Lean layout: the two real cameras and only the prompt's valid tokens.
    probe = rollout.make_loop_config(task, model.replace(cameras=model.cameras[:2]), "identity")
    valid = int(np.asarray(rollout.instruction_tokens(probe)[1]).sum())
    lean = model.replace(cameras=model.cameras[:2], max_token_len=valid, runtime="fast")
    runtime_params = jax.block_until_ready(models.prepare_params(lean, params))
    openpi = len(model.cameras) >= 3 and not args.no_openpi  # openpi's 3-camera layout
    if not openpi:
        del params  # only the openpi row reads the checkpoint's own tree
    openpi2 = lean.replace(
        max_token_len=model.max_token_len if args.model != "tiny" else 48, runtime="reference"
    )
    openpi3 = model.replace(max_token_len=openpi2.max_token_len, runtime="reference")
    driver_fn = None
    if args.driver == "expert":
        expert = sim.expert(args.task, horizon=model.action_horizon)
        driver_fn = jax.jit(lambda env: expert(env, jax.random.key(0)))
    size = model.vision.image_size
    zero_camera = jnp.zeros((1, size, size, 3), jnp.uint8)

    def fast_row(name):
        base, changes = parse_row(name)
        compressor = compressors.get(base).replace(**changes)
        if args.retention is not None and hasattr(compressor.config, "retention"):
            compressor = compressor.replace(retention=args.retention)  # the baselines at ρ
        compressor, _ = fit_compressor(compressor, lean, {})  # FastV's K < depth
        cfg = rollout.make_loop_config(task, lean, compressor, num_calls=args.calls)
        text = rollout.instruction_tokens(cfg)
        act = lambda loop, reduced, bucket: deploy.act_compact(
            cfg, runtime_params, text, reduced, bucket, deploy.sampling_key(loop)
        )
        return Row(name, cfg, runtime_params, text, act)

    def openpi_row():
        cfg = rollout.make_loop_config(task, openpi2, "identity", num_calls=args.calls)
        text = rollout.instruction_tokens(cfg)
        act = lambda loop, reduced, bucket: _openpi_act(
            cfg, openpi3, params, text, reduced, zero_camera, deploy.sampling_key(loop)
        )
        slots = len(openpi3.cameras) * openpi3.tokens_per_camera
        return Row("openpi", cfg, params, text, act, bucketed=False, slots=slots)

    names = [name for name in args.compressors.split(",") if name]
    plan = [("lean", lambda: fast_row("identity"))]
    plan += [("openpi", openpi_row)] if openpi else []
    plan += [(name, functools.partial(fast_row, name)) for name in names]
    num_tokens = probe.num_tokens
    buckets = make_buckets(num_tokens)
    device = jax.devices()[0]
    slug = device_tag(device)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"bench_latency_{slug}{SUFFIX[args.model]}"
    info = {
        "provenance": provenance(), "model": model.name, "weights": weights, "dtype": model.dtype,
        "resolution": resolution, "retention": args.retention, "task": args.task,
        "driver": args.driver,
        "calls": args.calls, "interleaved": args.interleave, "lean_text_tokens": valid, "buckets": list(buckets), "rows": [],
        "fit": summarize([], num_tokens), "not_run": [],
        "setup_s": time.perf_counter() - started,
    }  # fmt: skip
    if args.interleave:  # every row's calls in turn: one pass, no budget between rows
        plan = [(label, make()) for label, make in plan]
        results = run_rows([row for _, row in plan], args.calls, buckets, driver_fn, args.seed)
        for (label, _), result in zip(plan, results, strict=True):
            add_result(info, label, result, num_tokens, stem)
        plan = []
    for label, make in progress.track(plan, "bench_latency", unit="row", watchdog=None):
        if time.perf_counter() - started > args.budget_s:
            info["not_run"].append(label)
            print(f"[budget] skipped {label}", flush=True)
            continue
        print(f"[{time.perf_counter() - started:6.1f}s] row {label}", flush=True)
        result = run_row(make(), args.calls, buckets, driver_fn, args.seed)
        add_result(info, label, result, num_tokens, stem)
    write(stem, info)
    print(markdown(info))
    return info


def add_result(info: dict, label: str, result: dict, num_tokens: int, stem) -> None:
    """A row's result into ``info`` (the fit and speedups refreshed), printed and written."""
    result["row"] = label
    info["rows"].append(result)
    info["fit"] = summarize(info["rows"], num_tokens)
    brief = {k: v for k, v in result.items() if not k.startswith("per_call")}
    print(json.dumps(brief), flush=True)
    write(stem, info)


def write(stem: pathlib.Path, info: dict) -> None:
    stem.with_suffix(".json").write_text(json.dumps(info, indent=2))
    stem.with_suffix(".md").write_text(markdown(info))


if __name__ == "__main__":
    main()
