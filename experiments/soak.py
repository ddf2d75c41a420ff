"""Soak: the deployment loop for many model calls with faults injected at random.

The bucketed deployment loop of `depthcache_jax.deploy` (render → encode → compress → compact →
model → MJX, auto-reset), call after call, with the faults a deployed policy meets injected at
random between its pieces:

* ``depth_holes``: 30% of the primary depth pixels become 0, NaN, inf or -1 (sensor holes);
* ``depth_blackout``: the whole primary depth map reads 0 or NaN (sensor gone);
* ``nan_tokens``: ``nan_token_count`` image tokens of one view turn NaN (a broken encoder);
* ``frozen_camera``: both cameras deliver the same frame for the next 2–6 calls (attention and
  action chunk stay live);
* ``teleport_target``: the target cube jumps to a random place on the table (a person moves it);
* ``duplicate_frame``: the previous call's frame is delivered again, as it was;
* ``dropped_frame``: a frame is lost: the robot executes the previous chunk once more before the
  next frame is taken;
* ``episode_reset``: an operator reset in mid-episode (a fresh scene, a fresh compressor state).

A warmup phase compiles every piece and bucket and injects every fault once; after it the loop must
compile nothing. Reported: model calls, fault counts per kind, recompiles after warmup (must be 0),
host memory growth (RSS after warmup → end, MB), non-finite actions (must be 0), non-finite tokens
reported by the compressor against those injected (must match), latency p50/p99 per call.

CPU-sized by default: the ``tiny`` policy (two cameras, 32² images, 4×4 patches per view) with
random weights (the soak is about robustness, not success); 10,000 calls with DepthCache, then
2,000 with ``tome_uniform``, which merges every frame (with random weights DepthCache stays at
nearly full resolution, see the README), so the merge and compaction paths are soaked too.

Usage::

    python experiments/soak.py                                  # CPU, ~15 min on 2 shared cores
    python experiments/soak.py --runs depthcache:200 --out-name soak_cpu_short

Writes ``experiments/results/<out-name>.{json,md}`` (default ``soak_cpu``) with command, commit,
device and date. ``tests/test_soak.py`` runs a short variant in CI.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import depthcache_jax.sim  # noqa: E402, F401, I001  (MJX imported without its warp messages)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from common import provenance  # noqa: E402

from depthcache_jax import deploy, models, rollout  # noqa: E402
from depthcache_jax.compact import make_buckets, select_bucket  # noqa: E402
from depthcache_jax.models.config import tiny_config  # noqa: E402
from depthcache_jax.sim.scene import CUBE_HALF  # noqa: E402

RESULTS = ROOT / "experiments" / "results"
FAULTS = (
    "depth_holes",
    "depth_blackout",
    "nan_tokens",
    "frozen_camera",
    "teleport_target",
    "duplicate_frame",
    "dropped_frame",
    "episode_reset",
)
#: Default per-call probability of each fault (independent draws; about 0.2 faults per call).
RATES = (0.05, 0.02, 0.03, 0.02, 0.02, 0.03, 0.03, 0.01)
#: Where a teleported cube may land (world xy, m): the table area of the cube grid.
TABLE_LOW, TABLE_HIGH = (-0.15, -0.30), (0.15, 0.03)


@dataclasses.dataclass(frozen=True)
class SoakConfig:
    """Settings of one soak run.

    Attributes:
      calls: model calls after warmup.
      warmup_calls: calls of the warmup phase (each fault once in turn, then none); their compiles,
        memory and latency are left out of the figures.
      rates: per-call probability of each fault of `FAULTS`, in that order.
      nan_token_count: tokens one ``nan_tokens`` fault corrupts.
      frozen_calls: ``(min, max)`` calls a frozen camera lasts.
      compressor: registry name.
      model: ``"tiny"`` (CPU) or ``"policy_small"``.
      resolution: render size of both cameras.
      seed: seeds the scenes, the weights and the fault draws.
    """

    calls: int = 10_000
    warmup_calls: int = 2 * len(FAULTS)
    rates: tuple[float, ...] = RATES
    nan_token_count: int = 2
    frozen_calls: tuple[int, int] = (2, 6)
    compressor: str = "depthcache"
    model: str = "tiny"
    resolution: int = 32
    seed: int = 0

    def __post_init__(self):
        if len(self.rates) != len(FAULTS) or not all(0.0 <= r <= 1.0 for r in self.rates):
            raise ValueError(f"SoakConfig.rates: {len(FAULTS)} probabilities in [0, 1] needed")
        if self.warmup_calls < len(FAULTS):
            raise ValueError(f"SoakConfig.warmup_calls must be >= {len(FAULTS)} (each fault once)")


# ---- the faults, each one jitted piece (compiled once, in warmup) ---------------------------------


@jax.jit
def corrupt_frame(frame, key, index, holes, blackout, nan_tokens, nan_count):
    """The sensor and encoder faults on one `Frame` (flags are traced: one compile for all)."""
    key = jax.random.fold_in(key, index)
    k_mask, k_value, k_black, k_view, k_patch = jax.random.split(key, 5)
    depth = frame.depth[0]
    hole = jax.random.uniform(k_mask, depth.shape) < 0.3
    values = jnp.array([0.0, jnp.nan, jnp.inf, -1.0], depth.dtype)
    hole_values = values[jax.random.randint(k_value, depth.shape, 0, 4)]
    depth = jnp.where(holes & hole, hole_values, depth)
    black = jnp.where(jax.random.uniform(k_black) < 0.5, 0.0, jnp.nan).astype(depth.dtype)
    depth = jnp.where(blackout, black, depth)
    view = jax.random.randint(k_view, (), 0, len(frame.tokens))
    tokens = []
    for index, view_tokens in enumerate(frame.tokens):
        order = jax.random.permutation(jax.random.fold_in(k_patch, index), view_tokens.shape[0])
        rows = (
            jnp.zeros(view_tokens.shape[0], bool)
            .at[order]
            .set(jnp.arange(view_tokens.shape[0]) < nan_count)
        )
        hit = nan_tokens & (view == index) & rows
        tokens.append(jnp.where(hit[:, None], jnp.nan, view_tokens))
    return frame.replace(tokens=tuple(tokens), depth=(depth, *frame.depth[1:]))


@functools.partial(jax.jit, static_argnums=0)
def teleport_target(cfg, loop, key, index):
    """The target cube (the plan's first object) jumps to a random spot on the table, at rest."""
    key = jax.random.fold_in(key, index)
    scene = cfg.task.scene
    env = loop.env
    cube = jnp.maximum(env.plan_obj[0], 0)
    qpos_at = jnp.asarray(scene.cube_qpos_adr)[cube]
    qvel_at = jnp.asarray(scene.cube_qvel_adr)[cube]
    xy = jax.random.uniform(key, (2,), minval=jnp.array(TABLE_LOW), maxval=jnp.array(TABLE_HIGH))
    position = jnp.concatenate([xy, jnp.array([CUBE_HALF])]).astype(env.data.qpos.dtype)
    qpos = jax.lax.dynamic_update_slice(env.data.qpos, position, (qpos_at,))
    qvel = jax.lax.dynamic_update_slice(
        env.data.qvel, jnp.zeros(6, env.data.qvel.dtype), (qvel_at,)
    )
    data = env.data.replace(qpos=qpos, qvel=qvel)
    data = mjx.camlight(cfg.task.mjx_model, mjx.kinematics(cfg.task.mjx_model, data))
    return loop.replace(env=env.replace(data=data))


@functools.partial(jax.jit, static_argnums=0)
def reset_episode(cfg, loop):
    """An operator reset: the next episode's fresh scene and compressor state, now (the same
    fresh state the loop's auto-reset builds)."""
    return rollout._fresh(
        cfg, loop.key, loop.episode + 1, loop.total_calls, loop.task, loop.clock.latency
    )


# ---- the run --------------------------------------------------------------------------------------


def rss_mb() -> float:
    """Resident set size of this process now (MB; Linux ``/proc``, else the peak)."""
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_setup(config: SoakConfig):
    """``(loop config, params, text)`` for the soak's policy, compressor and scene."""
    if config.model == "tiny":
        model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    else:
        model = models.get_config(config.model)
    cfg = rollout.make_loop_config(
        "pick_place", model, config.compressor, resolution=config.resolution
    )
    params = models.init_params(model, jax.random.key(config.seed))
    return cfg, params, rollout.instruction_tokens(cfg)


def run(config: SoakConfig, *, progress: bool = True) -> dict:
    """Runs the soak; returns the report (see the module docstring)."""
    cfg, params, text = make_setup(config)
    buckets = make_buckets(cfg.num_tokens)
    rng = np.random.default_rng(config.seed)
    # Keys are folded in inside the jitted faults: indexing a key array on the host with a new
    # int each call would compile a new slice every call.
    fault_key = jax.random.key(config.seed + 1)
    loop = deploy._init_loop(cfg, jax.random.key(config.seed))
    counts = dict.fromkeys(FAULTS, 0)
    last = {"frame": None, "injected": 0, "kept": None, "count": 0, "carrying": None}
    frozen, frozen_left = None, 0
    report = {
        "nonfinite_actions": 0,
        "nonfinite_tokens_reported": 0,
        "nonfinite_tokens_injected": 0,
        "episodes_ended": 0,
    }
    latency, compress_ms, tokens = [], [], []
    total = config.warmup_calls + config.calls
    bar = tqdm(total=total, desc=f"soak {config.compressor}", disable=not progress)
    compiles_at_warmup = traces_at_warmup = rss_at_warmup = None
    rss_trace = []
    for index in range(total):
        warm = index >= config.warmup_calls
        if index == config.warmup_calls:
            compiles_at_warmup = deploy.BACKEND_COMPILES["count"]
            traces_at_warmup = dict(deploy.TRACES)
            rss_at_warmup = rss_mb()
            for name in counts:
                counts[name] = 0
            for name in report:
                report[name] = 0
        if warm:
            faults = dict(zip(FAULTS, rng.random(len(FAULTS)) < np.asarray(config.rates)))
        else:  # each fault once in turn, then clean calls
            faults = {name: index == n for n, name in enumerate(FAULTS)}
        if index == 0:
            faults["duplicate_frame"] = faults["dropped_frame"] = False  # nothing to repeat yet
        step_index = np.int32(index)
        start = time.perf_counter()
        if faults["episode_reset"]:
            loop = reset_episode(cfg, loop)
        if faults["teleport_target"]:
            loop = teleport_target(
                deploy._canonical(cfg, keep_compressor=False), loop, fault_key, step_index
            )
        if faults["dropped_frame"] and last["kept"] is not None:
            loop, _ = deploy.finish(
                cfg,
                loop,
                loop.compressor,
                loop.chunk,
                loop.attention,
                last["kept"],
                last["count"],
                last["carrying"],
            )
        frame, _, carrying = deploy.observe(cfg, params, loop)
        if frozen_left > 0:
            frame = frozen.replace(
                attention=frame.attention, actions=frame.actions, carrying=frame.carrying
            )
            frozen_left -= 1
        elif faults["frozen_camera"]:
            frozen, frozen_left = frame, int(rng.integers(*config.frozen_calls, endpoint=True)) - 1
        if faults["duplicate_frame"] and last["frame"] is not None:
            frame, injected = last["frame"], last["injected"]
        else:
            frame = corrupt_frame(
                frame,
                fault_key,
                step_index,
                faults["depth_holes"],
                faults["depth_blackout"],
                faults["nan_tokens"],
                config.nan_token_count,
            )
            injected = config.nan_token_count if faults["nan_tokens"] else 0
        stepped = time.perf_counter()
        reduced, compressor_state = jax.block_until_ready(
            deploy.compress(cfg, loop.compressor, frame)
        )
        compressed = time.perf_counter()
        count, bad = (int(x) for x in jax.device_get((reduced.num_tokens, reduced.num_nonfinite)))
        bucket = select_bucket(count, buckets)
        if index == 0:  # warmup: compile the model for every bucket now, not when first needed
            for capacity in buckets:
                deploy.act_compact(cfg, params, text, reduced, capacity, deploy.sampling_key(loop))
        chunk, attention, kept, used = deploy.act_compact(
            cfg, params, text, reduced, bucket, deploy.sampling_key(loop)
        )
        loop, record = deploy.finish(
            cfg, loop, compressor_state, chunk, attention, kept, used, carrying
        )
        chunk, done = jax.device_get((chunk, record.done))
        latency.append((time.perf_counter() - start) * 1e3)
        compress_ms.append((compressed - stepped) * 1e3)
        tokens.append(count)
        report["nonfinite_actions"] += int(not np.isfinite(chunk).all())
        report["nonfinite_tokens_reported"] += bad
        report["nonfinite_tokens_injected"] += injected
        report["episodes_ended"] += int(done)
        for name, happened in faults.items():
            counts[name] += int(happened)
        last.update(frame=frame, injected=injected, kept=kept, count=used, carrying=carrying)
        if warm and (index - config.warmup_calls) % 250 == 0:
            rss_trace.append((index - config.warmup_calls, rss_mb()))
        bar.update(1)
        if index % 50 == 0:
            bar.set_postfix(tokens=count, rss_mb=f"{rss_mb():.0f}")
    bar.close()
    rss_end = rss_mb()
    warm_latency = np.asarray(latency[config.warmup_calls :])
    warm_compress = np.asarray(compress_ms[config.warmup_calls :])
    state_finite = all(
        bool(np.isfinite(np.asarray(leaf)).all())
        for leaf in jax.tree.leaves(loop.compressor)
        if np.issubdtype(np.asarray(leaf).dtype, np.floating)
    )
    new_traces = {
        k: v - traces_at_warmup.get(k, 0)
        for k, v in deploy.TRACES.items()
        if v > traces_at_warmup.get(k, 0)
    }
    slope = np.polyfit(*np.asarray(rss_trace).T, 1)[0] * 1000 if len(rss_trace) > 2 else 0.0
    return {
        "calls": config.calls,
        "warmup_calls": config.warmup_calls,
        "faults": counts,
        "recompiles_after_warmup": deploy.BACKEND_COMPILES["count"] - compiles_at_warmup,
        "retraces_after_warmup": new_traces,
        "rss_after_warmup_mb": rss_at_warmup,
        "rss_end_mb": rss_end,
        "rss_growth_mb": rss_end - rss_at_warmup,
        "rss_slope_mb_per_1000_calls": float(slope),
        "latency_ms_p50": float(np.percentile(warm_latency, 50)),
        "latency_ms_p99": float(np.percentile(warm_latency, 99)),
        "compressor_ms_p50": float(np.percentile(warm_compress, 50)),
        "compressor_ms_p99": float(np.percentile(warm_compress, 99)),
        "tokens_mean": float(np.mean(tokens[config.warmup_calls :])),
        "num_tokens_total": cfg.num_tokens,
        "compressor_state_finite": state_finite,
        **report,
        "settings": {
            **dataclasses.asdict(config),
            "rates": dict(zip(FAULTS, config.rates)),
            "buckets": list(buckets),
            "calls_per_episode": cfg.calls_per_episode,
            "execute": cfg.execute,
        },
    }


def _table(result: dict) -> list[str]:
    s = result["settings"]
    faults = " | ".join(f"{k}: {v}" for k, v in result["faults"].items())
    return [
        f"## `{s['compressor']}`: {result['calls']} calls",
        "",
        f"Policy `{s['model']}` (random weights), task pick_place at {s['resolution']}², "
        f"{result['num_tokens_total']} image tokens, buckets {s['buckets']}, "
        f"{s['calls_per_episode']} calls of {s['execute']} actions per episode; "
        f"{result['warmup_calls']} warmup calls (every piece and bucket compiled, every fault "
        "once) are left out of the figures.",
        "",
        "| figure | value | must be |",
        "|---|---|---|",
        f"| model calls (after warmup) | {result['calls']} | |",
        f"| recompiles after warmup (XLA backend compiles) | {result['recompiles_after_warmup']} "
        "| 0 |",
        f"| non-finite actions | {result['nonfinite_actions']} | 0 |",
        f"| non-finite tokens reported / injected | {result['nonfinite_tokens_reported']} / "
        f"{result['nonfinite_tokens_injected']} | equal |",
        f"| compressor state finite at the end | {result['compressor_state_finite']} | True |",
        f"| host RSS after warmup → end (growth) | {result['rss_after_warmup_mb']:.0f} → "
        f"{result['rss_end_mb']:.0f} MB ({result['rss_growth_mb']:+.1f} MB; slope "
        f"{result['rss_slope_mb_per_1000_calls']:+.2f} MB per 1000 calls) | bounded |",
        f"| latency per call p50 / p99 | {result['latency_ms_p50']:.1f} / "
        f"{result['latency_ms_p99']:.1f} ms | |",
        f"| compressor step p50 / p99 | {result['compressor_ms_p50']:.2f} / "
        f"{result['compressor_ms_p99']:.2f} ms | |",
        f"| image tokens per call (mean) | {result['tokens_mean']:.1f} of "
        f"{result['num_tokens_total']} | |",
        f"| episodes ended (success or time limit) | {result['episodes_ended']} | |",
        "",
        f"Faults injected after warmup: {faults}.",
        "",
    ]


def write(results: dict, name: str) -> tuple[pathlib.Path, pathlib.Path]:
    """``experiments/results/<name>.{json,md}`` of ``{"runs": {compressor: report}, ...}``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    json_path, md_path = RESULTS / f"{name}.json", RESULTS / f"{name}.md"
    json_path.write_text(json.dumps(results, indent=2) + "\n")
    p = results["provenance"]
    runs = results["runs"]
    lines = [
        "# Soak: the deployment loop with faults",
        "",
        f"Command: `{p['command']}`  ",
        f"Commit: `{p['commit']}`, device: `{p['device']}`, date: {p['date']}, jax {p['jax']}  ",
        f"Total: {sum(r['calls'] for r in runs.values())} model calls after warmup in "
        f"{results['wall_s'] / 60:.1f} min, all checks {'passed' if results['ok'] else 'FAILED'}.",
        "",
    ]
    for result in runs.values():
        lines += _table(result)
    lines += [
        "Latency is one whole call on a shared, loaded 2-core CPU (render + encode + faults + "
        "compressor + compact + model + MJX), so p99 mostly measures the other processes.",
        "",
    ]
    md_path.write_text("\n".join(lines))
    return json_path, md_path


def passed(result: dict) -> bool:
    """The soak's must-be figures of one run."""
    return (
        result["recompiles_after_warmup"] == 0
        and result["nonfinite_actions"] == 0
        and result["nonfinite_tokens_reported"] == result["nonfinite_tokens_injected"]
        and result["compressor_state_finite"]
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument(
        "--runs",
        default="depthcache:10000,tome_uniform:2000",
        help="comma-separated COMPRESSOR:CALLS (calls after warmup), run one after the other",
    )
    parser.add_argument("--model", default=SoakConfig.model, choices=("tiny", "policy_small"))
    parser.add_argument("--resolution", type=int, default=SoakConfig.resolution)
    parser.add_argument("--seed", type=int, default=SoakConfig.seed)
    parser.add_argument("--out-name", default="soak_cpu", help="results file name (no suffix)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    origin = provenance()  # at the start: the code that runs, even if the tree changes meanwhile
    runs = {}
    for item in args.runs.split(","):
        name, _, calls = item.partition(":")
        config = SoakConfig(
            calls=int(calls or SoakConfig.calls),
            compressor=name.strip(),
            model=args.model,
            resolution=args.resolution,
            seed=args.seed,
        )
        runs[config.compressor] = run(config, progress=not args.no_progress)
    results = {
        "runs": runs,
        "ok": all(passed(r) for r in runs.values()),
        "wall_s": time.perf_counter() - start,
        "provenance": origin,
    }
    paths = write(results, args.out_name)
    print(paths[1].read_text())
    print("wrote " + ", ".join(map(str, paths)))
    return 0 if results["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
