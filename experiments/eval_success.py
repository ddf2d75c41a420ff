"""Success rate per compressor, many seeds under ``vmap``: the closed loop of `depthcache_jax.rollout`.

For each compressor (by registry name) one jitted ``vmap(rollout)`` over ``--seeds`` environments
(different seeds → different initial scenes) runs one episode each (``⌈max_steps / execute⌉`` model
calls; an episode that succeeds early auto-resets and the rest is ignored). Reported per compressor:
success rate (episode 0 of every seed), image tokens per model call and retention ρ over episode 0,
compile and run wall time, episodes per second. The policy is the trained checkpoint
(``checkpoints/<model>_<task>``) when present, else random weights (then success is meaningless,
and the result file says so).

``--tasks a,b`` (or ``all``) runs several tasks in one compile per compressor: each environment
carries its task as data (`depthcache_jax.rollout.TaskSpec`: plan, push switch, episode length)
and its own instruction, the scan lasts the longest task's episode, and each task's seeds are
those it gets alone (`evaluate_tasks`). A baseline run at DepthCache's ρ (``--match-rho``) has a
token count per task, so it compiles per task.

``--latency-mode sync|async|rtc --latency-ms 0,50,100`` runs the loop in which the world keeps
going while the model thinks (docs/latency.md; rtc: real-time chunking): each latency's seeds are
the same scenes, all latencies run in one compile per compressor and task (`evaluate_latencies`), and each row (``name@X ms``)
adds the completion time in simulated seconds (median, p90) and, for ``perturb``, the recovery
time from the push to the grasp. This is the latency sweep and the extended-scenario table of
issue 28 (``--tasks sort,perturb --match-rho``: the baselines at DepthCache's ρ of the first
latency). ``--latency-from cpu=A.json,h100=B.json`` instead gives each compressor its own measured
policy time in each `bench_latency` report (rows ``name@cpu (X ms)``); latencies that wait the
same number of control steps share one rollout (`distinct_delays`).

``--devices N`` (default: every device JAX sees) splits the environments over a 1-D mesh of N
devices (`depthcache_jax.sharding`: ``shard_map`` of ``vmap(rollout)`` per device). A device runs
its environments as vmaps of ``--chunk`` (default ``⌈seeds / all devices⌉``, the same for every
``--devices``), one after another, so 1 and N devices run the same per-device program and give
the same results bit for bit (``tests/test_sharding.py``). The seeds are padded with copies of
seed 0 to a whole number of chunks per device; the padding is dropped before anything is counted.
On XLA:CPU a chunk is at most 32 environments (`sharding.CPU_MAX_CHUNK`; a larger ``--chunk`` is
refused): the vmapped MJX step deadlocks there at 48 (docs/development.md).

Writes ``experiments/results/eval_success_<task>_<device>[_x<N>].{json,md}`` (``_x<N>`` for N > 1)
with command, commit, device and date.

Usage:
  python experiments/eval_success.py --seeds 4 --compressors identity,depthcache          # CPU
  JAX_PLATFORMS=cuda python experiments/eval_success.py --tasks all --seeds 128 --match-rho \
      --compressors identity,depthcache,fastv,tome_uniform,random,pool2x2                 # GPU
  JAX_PLATFORMS=cuda python experiments/eval_success.py --seeds 64 \\
      --compressors identity,depthcache,tome_uniform,random,pool2x2,fastv                 # GPU
  JAX_PLATFORMS=cuda python experiments/eval_success.py --seeds 512 --devices 8 ...       # 8 GPUs
  python experiments/eval_success.py --model policy_cpu --tasks sort,perturb --seeds 64 \
      --latency-mode async --latency-ms 0,50,100,200 --chunk 16                          # CPU
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import dataclasses  # noqa: E402
import functools  # noqa: E402

from common import device_tag, run_record, write_results  # noqa: E402

from depthcache_jax import (  # noqa: E402
    compressors,
    diagnostics,
    latency,
    mappings,
    progress,
    rollout,
    sharding,
    sim,
)
from depthcache_jax.cli import (  # noqa: E402
    fit_compressor,
    parse_overrides,
    resolve_loop,
    shared_checkpoint,
)
from depthcache_jax.models import rtc  # noqa: E402


def rtc_settings(args) -> dict:
    """The `LoopConfig` RTC fields of ``--rtc-beta`` / ``--rtc-schedule`` (``rtc`` mode only)."""
    if args.latency_mode != "rtc":
        return {}
    return {"rtc_max_guidance_weight": args.rtc_beta, "rtc_schedule": args.rtc_schedule}


@functools.cache
def batched_rollout(cfg, mesh, chunk: int, per_env_task: bool = False):
    """``vmap(rollout)`` over keys in chunks, split over ``mesh``: jitted once per argument set.
    With ``per_env_task`` the arguments are ``(params, text, key, task)``, the last three per
    environment (`rollout.TaskSpec`: several tasks in one compile). A loop whose world keeps going
    while the model thinks (``cfg.latency_mode`` sync, async or rtc) takes one more per-environment
    argument, its `latency.Latency`: several latencies run in one compile."""
    timed = (0,) if cfg.latency_mode != "off" else ()
    if per_env_task:
        fn = lambda params, text, key, task, *lat: rollout.rollout(
            cfg, params, text, key, task, *lat
        )  # noqa: E731
        return sharding.data_parallel(
            fn, mesh, (None, 0, 0, 0, *timed), chunk, on_chunk=progress.chunk_done
        )
    fn = lambda params, text, key, *lat: rollout.rollout(cfg, params, text, key, None, *lat)  # noqa: E731
    return sharding.data_parallel(
        fn, mesh, (None, None, 0, *timed), chunk, on_chunk=progress.chunk_done
    )


def rollout_seeds(
    cfg, params, text, keys, mesh, chunk: int | None = None, tasks=None, lats=None
) -> tuple[rollout.StepRecord, dict]:
    """The records of ``vmap(rollout)`` over ``keys`` on ``mesh`` (padding run, then dropped).

    Args:
      cfg, params, text: as for `rollout.rollout`.
      keys: ``[S]`` one PRNG key per environment.
      mesh: a `sharding.make_mesh` mesh.
      chunk: environments per vmap; default `sharding.default_chunk` (independent of ``mesh``).
      tasks: optional ``[S]`` stacked `rollout.TaskSpec`, one per environment; then ``text`` is
        per environment too (``[S, L]`` tokens and mask).
      lats: ``[S]`` stacked `latency.Latency`, one per environment, for a ``cfg`` with a
        latency mode (required then).

    Returns:
      ``(records, timing)``: host `StepRecord` with leading ``[S, num_calls]`` axes; ``timing``
      holds ``compile_s``, ``run_s`` and the padded batch (``rows``, ``per_device``, ``chunk``).
    """
    chunk = sharding.default_chunk(keys.shape[0]) if chunk is None else int(chunk)
    if (lats is None) != (cfg.latency_mode == "off"):
        raise ValueError(f"rollout_seeds: latency_mode {cfg.latency_mode!r} with lats={lats!r}")
    per_env = (keys,) if tasks is None else (text, keys, tasks)
    per_env += () if lats is None else (lats,)
    padded, size = sharding.pad_batch(per_env, mesh, chunk)
    padded = sharding.shard_batch(padded, mesh)
    shared = (params,) if tasks is not None else (params, text)
    shared = sharding.replicate(shared, mesh)
    args = (*shared, *padded)
    rows = int(jax.tree.leaves(padded)[0].shape[0])
    what = f"{cfg.compressor.name}, {size} envs"
    progress.status(f"compiling {what}")
    start = time.perf_counter()
    compiled = batched_rollout(cfg, mesh, chunk, tasks is not None).lower(*args).compile()
    compile_s = time.perf_counter() - start
    progress.status(f"running {what}")
    start = time.perf_counter()
    # A bar over the chunks of one device (each runs as many, at the same time): the compiled
    # program reports each chunk as it ends (`progress.chunk_done`), so a stuck one shows.
    with progress.Progress(what, rows // mesh.size // chunk, chunks=True):
        _, records = jax.block_until_ready(compiled(*args))
        jax.effects_barrier()  # the last chunk's report
    run_s = time.perf_counter() - start
    timing = {
        "compile_s": compile_s,
        "run_s": run_s,
        "rows": rows,
        "per_device": rows // mesh.size,
        "chunk": chunk,
    }
    return sharding.unpad(sharding.gather(records), size), timing


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % for ``z = 1.96``).

    >>> [round(x, 3) for x in wilson(9, 10)]
    [0.596, 0.982]
    """
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (float(max(0.0, centre - half)), float(min(1.0, centre + half)))


def chunk_change(actions: np.ndarray, first: np.ndarray, execute: int) -> float:
    """Frame-to-frame change of the action chunks: the mean |a| difference between the part of a
    call's chunk that was not executed and the next call's prediction for the same steps, over
    consecutive calls of episode 0 (``actions [S, C, H, A]``, ``first [S, C]``). Smoother
    re-planning gives smaller values (the paper's argument for progressive merging)."""
    horizon = actions.shape[2]
    if execute >= horizon or actions.shape[1] < 2:
        return float("nan")
    late = actions[:, :-1, execute:]  # what call t planned for after its executed prefix
    early = actions[:, 1:, : horizon - execute]  # what call t+1 plans for the same steps
    pair = first[:, :-1] & first[:, 1:]
    diff = np.abs(late - early).mean(axis=(2, 3))
    return float(diff[pair].mean()) if pair.any() else float("nan")


def evaluate(
    cfg, params, text, seeds: int, base_seed: int, mesh=None, chunk: int | None = None
) -> dict:
    """One compressor: ``vmap(rollout)`` over seeds (split over ``mesh``, default one device,
    in vmaps of ``chunk``: `rollout_seeds`); success and tokens over episode 0."""
    mesh = sharding.make_mesh(1) if mesh is None else mesh
    keys = jax.random.split(jax.random.key(base_seed), seeds)
    records, timing = rollout_seeds(cfg, params, text, keys, mesh, chunk)
    return summarize(cfg, records, timing, mesh, cfg.calls_per_episode)


def evaluate_latencies(
    cfg, params, text, seeds: int, base_seed: int, latency_ms, mesh=None, chunk=None
) -> dict[float, dict]:
    """One compressor at several latencies in **one compile**: ``seeds`` environments per
    latency (the keys `evaluate` gives them, so each latency sees the same scenes), each waiting
    ``latency_ms`` per model call (`latency.fixed_ms`, converted at the sim's control rate) in
    ``cfg.latency_mode``. Returns ``{ms: evaluate's summary}``."""
    if cfg.latency_mode == "off":
        raise ValueError("evaluate_latencies: cfg.latency_mode is 'off' (the world waits)")
    mesh = sharding.make_mesh(1) if mesh is None else mesh
    latency_ms = [float(ms) for ms in latency_ms]
    keys = jax.random.split(jax.random.key(base_seed), seeds)
    keys = jax.numpy.concatenate([keys] * len(latency_ms))
    lats = [latency.fixed_ms(ms) for ms in latency_ms]
    lats = jax.tree.map(lambda *xs: np.repeat(np.stack(xs), seeds, axis=0), *lats)
    records, timing = rollout_seeds(cfg, params, text, keys, mesh, chunk, lats=lats)
    rows = len(latency_ms) * seeds
    out = {}
    for index, ms in enumerate(latency_ms):
        part = jax.tree.map(lambda x, i=index: x[i * seeds : (i + 1) * seeds], records)
        out[ms] = summarize(cfg, part, timing, mesh, cfg.calls_per_episode, rows=rows)
        out[ms] |= {"latency_ms": ms, "latency_mode": cfg.latency_mode}
        if cfg.latency_mode == "rtc":  # which RTC: the plots and tables tell the variants apart
            out[ms] |= {
                "rtc_max_guidance_weight": cfg.rtc_max_guidance_weight,
                "rtc_schedule": cfg.rtc_schedule,
            }
    return out


def evaluate_tasks(
    cfg, params, tasks, seeds: int, base_seed: int, mesh=None, chunk: int | None = None
) -> dict[str, dict]:
    """One compressor on several tasks in **one compile**: each task's `rollout.TaskSpec` and
    instruction per environment (`rollout.task_spec`), ``seeds`` environments per task with the
    keys `evaluate` gives them, the scan as long as the longest task's episode.

    Args:
      cfg: the `rollout.LoopConfig` (its task sets the rendering; its compressor runs).
      tasks: `sim.Task` objects or task names (built like ``cfg.task``).

    Returns:
      ``{task name: evaluate's summary}``; the compile and run time are the shared call's
      (``tasks_in_compile`` says how many shared it).
    """
    mesh = sharding.make_mesh(1) if mesh is None else mesh
    tasks = [rollout.loop_task(cfg, t) for t in tasks]
    specs = [rollout.task_spec(cfg, t) for t in tasks]
    texts = [rollout.instruction_tokens(cfg, task=t) for t in tasks]
    calls = [int(s.episode_calls) for s in specs]
    cfg = dataclasses.replace(cfg, num_calls=max(calls))

    def repeat(trees):
        return jax.tree.map(lambda *xs: np.repeat(np.stack(xs), seeds, axis=0), *trees)

    keys = jax.random.split(jax.random.key(base_seed), seeds)
    keys = jax.numpy.concatenate([keys] * len(tasks))
    records, timing = rollout_seeds(
        cfg, params, repeat(texts), keys, mesh, chunk, tasks=repeat(specs)
    )
    out = {}
    for index, task in enumerate(tasks):
        rows = jax.tree.map(lambda x, i=index: x[i * seeds : (i + 1) * seeds], records)
        out[task.name] = summarize(cfg, rows, timing, mesh, calls[index], rows=len(tasks) * seeds)
        out[task.name]["tasks_in_compile"] = len(tasks)
    return out


def latency_plan(names, latency_ms, reports) -> dict[str, list[tuple[str, float]]]:
    """Per compressor, ``(row name, ms)`` of each latency it runs at: every ``latency_ms`` (rows
    ``name@X ms``), or with ``reports`` (``{tag: bench_latency report or its path}``) each
    compressor's own measured policy time in each report (`latency.bench_latency_ms`; rows
    ``name@tag (X ms)``).

    Raises:
      ValueError: a compressor that a report did not measure (naming both).
    """
    if not reports:
        return {name: [(f"{name}@{ms:g} ms", float(ms)) for ms in latency_ms] for name in names}
    measured = {tag: latency.bench_latency_ms(report) for tag, report in reports.items()}
    plan = {}
    for name in names:
        missing = [tag for tag, times in measured.items() if name not in times]
        if missing:
            known = sorted(measured[missing[0]])
            raise ValueError(f"--latency-from {missing}: no {name!r} row (measured: {known})")
        plan[name] = [(f"{name}@{tag} ({t[name]:.1f} ms)", t[name]) for tag, t in measured.items()]
    return plan


def distinct_delays(latency_ms, control_dt: float) -> dict[float, float]:
    """``{ms: the first ms of latency_ms with its delay}``: latencies that wait the same
    ⌈ms / control ms⌉ control steps give the same rollout (the loop sees only the steps), so each
    delay is run once (`latency.delay_steps`)."""
    first: dict[int, float] = {}
    out = {}
    for ms in latency_ms:
        steps = int(latency.delay_steps(latency.fixed_ms(ms), 0, control_dt))
        out[float(ms)] = first.setdefault(steps, float(ms))
    return out


def summarize(cfg, records, timing, mesh, calls_per_episode: int, rows: int | None = None) -> dict:
    """Success, tokens, re-inits and chunk change over episode 0 of each environment's records
    (``[S, num_calls]``), with the run's timing (``rows``: environments the timed call ran)."""
    seeds = int(records.episode.shape[0])
    rows = seeds if rows is None else rows
    run_s = timing["run_s"]
    first = records.episode == 0  # [seeds, calls]
    success = (records.success & first).any(axis=1)
    tokens = np.where(first, records.num_tokens, 0).sum(axis=1) / np.maximum(first.sum(axis=1), 1)
    reinits = np.where(first, records.reinits, 0).max(axis=1)
    return {
        "seeds": seeds,
        "success_rate": float(success.mean()),
        "successes": int(success.sum()),
        "success_ci95": list(wilson(int(success.sum()), seeds)),  # a list: JSON round-trips it
        "reinits_per_episode": float(reinits.mean()),
        "chunk_change": chunk_change(np.asarray(records.actions), first, cfg.execute),
        "tokens_per_call_mean": float(tokens.mean()),
        "retention_rho": float(tokens.mean() / cfg.num_tokens),
        "calls_per_episode": calls_per_episode,
        "devices": mesh.size,
        "per_device_batch": timing["per_device"],
        "chunk": timing["chunk"],
        "padding_envs": timing["rows"] - rows,
        "compile_s": timing["compile_s"],
        "run_s": run_s,
        # Every env runs num_calls calls (one episode, auto-reset after an early success).
        "episodes_per_s": rows / run_s,
        "ms_per_call_per_env": run_s * 1e3 / (rows * cfg.num_calls),
        **sim_time(records, cfg.task.control_dt),
        "stages": stage_summary(cfg, records, first, seeds),
    }


def stage_summary(cfg, records, first, seeds: int) -> dict | None:
    """`diagnostics.summarize` over episode 0 of every seed (None for records without)."""
    if records.diagnostics is None:
        return None
    primary = next(v for v in cfg.compressor.views if v.role == "primary").num_patches
    return diagnostics.summarize(records.diagnostics, first, seeds, primary)


def stage_row(name: str, stages: dict | None) -> str:
    """One markdown row of the stage table (docs/diagnostics.md)."""
    keys = ("warmup_share", "merging_share", "steady_share", "primary_rho", "steady_primary_rho")
    keys += ("reinits_per_episode", "restores_per_episode", "aux_merge_share")
    keys += ("protected_mean", "attended_mean")
    if stages is None:
        return f"| {name} |" + " – |" * len(keys)
    cells = ["–" if stages[k] is None else f"{stages[k]:.2f}" for k in keys]
    return f"| {name} | " + " | ".join(cells) + " |"


def sim_time(records, control_dt: float) -> dict:
    """Episode 0 of each environment in simulated seconds (`rollout.episode_stats`): completion
    time of the successful ones and push → grasp recovery time (median, p90; NaN when none), and
    the control steps waited per model call, and the jerk of the executed commands over every step
    and at the chunk boundaries (mean over seeds, m/s³; `depthcache_jax.smoothness`). None where
    no seed has the event."""
    seeds = int(records.episode.shape[0])
    firsts = [
        rollout.episode_stats(jax.tree.map(lambda x, i=i: x[i], records), control_dt)
        for i in range(seeds)
    ]
    completion = np.array([e["completion_s"][0] for e in firsts], float)
    recovery = np.array([e["recovery_s"][0] for e in firsts], float)

    def quantiles(values, name):
        values = values[np.isfinite(values)]
        if values.size == 0:
            return {f"{name}_median": None, f"{name}_p90": None}
        return {
            f"{name}_median": float(np.median(values)),
            f"{name}_p90": float(np.percentile(values, 90)),
        }

    return {
        **quantiles(completion, "completion_s"),
        **quantiles(recovery, "recovery_s"),
        "completion_s_all": [None if not np.isfinite(c) else float(c) for c in completion],
        "recovery_s_all": [None if not np.isfinite(c) else float(c) for c in recovery],
        "delay_steps_mean": float(np.mean([e["mean_delay"][0] for e in firsts])),
        "jerk_mean": _finite_mean([e["mean_jerk"][0] for e in firsts]),
        "boundary_jerk_mean": _finite_mean([e["boundary_jerk"][0] for e in firsts]),
    }


def _finite_mean(values) -> float | None:
    """The mean of the finite ``values``; None when there are none."""
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else None


def main(argv=None) -> dict:
    """Runs the evaluation; returns the result of ``--task``, or with ``--tasks`` a dict of the
    result per task (each also written to its own file)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick_place")
    parser.add_argument(
        "--tasks",
        default=None,
        help="comma-separated tasks, or 'all', run together: one compile per compressor for all "
        "of them (a `retention` matched by --match-rho compiles per task); one file per task",
    )
    parser.add_argument("--compressors", default="identity,depthcache")
    parser.add_argument("--seeds", type=int, default=4, help="seeds (environments) per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--model", default="policy_cpu", choices=("policy_cpu", "policy_small", "tiny")
    )
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--execute", type=int, default=None, help="default: policy.json, else 5")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="compressor override"
    )
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--sim-resolution", type=int, default=None)
    parser.add_argument(
        "--devices",
        type=int,
        default=None,
        help="split the seeds over the first N devices (default: all that JAX sees)",
    )
    parser.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="environments per vmap on a device (default: seeds / all devices, rounded up; on "
        "XLA:CPU at most 32, where the vmapped MJX step deadlocks at 48)",
    )
    parser.add_argument(
        "--match-rho",
        action="store_true",
        help="run depthcache first, then every compressor with a `retention` field (the baselines) "
        "at DepthCache's measured rho for that task, unless --set gives one",
    )
    parser.add_argument(
        "--latency-mode",
        default="off",
        choices=rollout.LATENCY_MODES,
        help="off: the world waits for the model; sync: the robot holds still while it thinks; "
        "async: it executes the previous chunk meanwhile; rtc: it does, and the new chunk is "
        "inpainted onto the actions executed meanwhile (real-time chunking; docs/latency.md)",
    )
    parser.add_argument(
        "--latency-ms",
        default="0",
        help="with --latency-mode sync/async/rtc: comma-separated ms per model call, all run in "
        "one compile per compressor and task (rows name@X ms)",
    )
    parser.add_argument(
        "--latency-from",
        default=None,
        metavar="TAG=REPORT,...",
        help="with --latency-mode sync/async/rtc, instead of --latency-ms: each compressor waits "
        "its own policy time from each bench_latency JSON (rows name@TAG), e.g. "
        "cpu=a.json,h100=b.json",
    )
    parser.add_argument(
        "--rtc-beta",
        type=float,
        default=rollout.LoopConfig.rtc_max_guidance_weight,
        help="with --latency-mode rtc: the guidance cap beta (default 5, the paper's; 0 = no "
        "guidance, the chunk positions RTC executes alone)",
    )
    parser.add_argument(
        "--rtc-schedule",
        default=rollout.LoopConfig.rtc_schedule,
        choices=rtc.SCHEDULES,
        help="with --latency-mode rtc: the soft mask, exp (the paper's) or zeros (hard masking)",
    )
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)
    try:
        args.latency_ms = [float(x) for x in args.latency_ms.split(",") if x.strip()]
    except ValueError:
        parser.error(f"--latency-ms {args.latency_ms!r}: comma-separated numbers of ms")
    if not args.latency_ms or min(args.latency_ms) < 0:
        parser.error(f"--latency-ms {args.latency_ms}: need one or more values >= 0")
    items = [item for item in (args.latency_from or "").split(",") if item]
    reports = dict(item.split("=", 1) for item in items if "=" in item)
    if args.latency_from is not None and (
        not reports or len(reports) < len(items) or args.latency_mode == "off"
    ):
        parser.error(f"--latency-from {args.latency_from!r}: TAG=REPORT,... with --latency-mode")

    try:
        mesh = sharding.make_mesh(args.devices, flag="--devices")
    except ValueError as error:
        parser.error(str(error))
    if args.seeds < 1:
        parser.error(f"--seeds {args.seeds}: need at least 1")
    try:  # on XLA:CPU at most sharding.CPU_MAX_CHUNK: the vmapped MJX step deadlocks above
        args.chunk = (
            None if args.chunk is None else sharding.check_chunk(args.chunk, flag="--chunk")
        )
    except ValueError as error:
        parser.error(str(error))
    task_names = [args.task]
    if args.tasks is not None:
        task_names = list(sim.TASK_NAMES) if args.tasks == "all" else args.tasks.split(",")
        task_names = [t.strip() for t in task_names if t.strip()]
        unknown = sorted(set(task_names) - set(sim.TASK_NAMES))
        if unknown or not task_names:
            parser.error(f"--tasks {args.tasks!r}: unknown {unknown}; known: {sim.TASK_NAMES}")
        args.task = task_names[0]
    if args.checkpoint is None:
        shared_checkpoint(args.model, task_names)
    model, params, note, names, base = resolve_loop(args)
    print(f"policy: {note}", flush=True)
    tasks = [
        sim.make(t, resolution=base.task.resolution, max_steps=args.max_steps) for t in task_names
    ]
    overrides = parse_overrides(args.set)
    if args.match_rho:
        names = ["depthcache", *(n for n in names if n != "depthcache")]
    results = {t.name: {} for t in tasks}
    try:
        latencies = latency_plan(names, args.latency_ms, reports)
    except (ValueError, OSError) as error:
        parser.error(str(error))

    def write() -> dict:  # after every compressor, so a run cut short keeps what it measured
        written = {
            task.name: write_task(
                args, argv, task, model, note, overrides, results[task.name], mesh, base.num_tokens
            )
            for task in tasks
        }
        if len(tasks) > 1:
            tag = device_tag(jax.devices()[0]) + (f"_x{mesh.size}" if mesh.size > 1 else "")
            record = run_record("eval_success", __file__, argv) | {"weights": note}
            summary = summary_table(results, seeds=args.seeds)
            record |= {"summary": summary}
            lines = [
                "# eval_success summary: success per task and Δ vs uncompressed (Tables I / III)",
                "",
                f"- command: `{record['command']}`",
                f"- git commit: `{record['git_commit']}`",
                f"- device: {mesh.size} x {jax.devices()[0].device_kind}",
                f"- date: {record['date']}",
                f"- policy: {model.name}; {note}",
                "",
                *render_summary(summary),
            ]
            write_results(os.path.join(args.out, f"eval_success_summary_{tag}"), record, lines)
        return written

    # One unit per compressor; each compiled call has its own bar over its chunks (rollout_seeds).
    for name in progress.track(names, "eval_success", unit="compressor", watchdog=None):
        # Every compressor compiles its own loops: give the last one's code back before the
        # process nears the kernel's cap on mappings (depthcache_jax.mappings).
        mappings.release_if_near_limit()
        # FastV's default layer 2 does not exist in a 2-layer model: clipped unless --set gives it.
        compressor, fitted = fit_compressor(compressors.get(name), model, overrides)
        if fitted:
            print(fitted, flush=True)
        fields = {f.name for f in dataclasses.fields(compressor.config)}
        chosen = {k: v for k, v in overrides.items() if k in fields}
        matched = args.match_rho and "retention" in fields and "retention" not in chosen
        if args.latency_mode != "off":  # a compile per task, every latency in it
            for task in tasks:
                settings = dict(chosen)
                if matched:  # DepthCache's rho at its first latency
                    first = results[task.name][latencies["depthcache"][0][0]]
                    settings["retention"] = round(first["retention_rho"], 4)
                cfg = rollout.make_loop_config(
                    task,
                    model,
                    compressor.replace(**settings),
                    execute=args.execute,
                    latency_mode=args.latency_mode,
                    **rtc_settings(args),
                )
                text = rollout.instruction_tokens(cfg)
                same = distinct_delays([ms for _, ms in latencies[name]], task.control_dt)
                per_ms = evaluate_latencies(
                    cfg, params, text, args.seeds, args.seed, sorted(set(same.values())), mesh,
                    args.chunk,
                )  # fmt: skip
                for row, ms in latencies[name]:
                    r = per_ms[same[ms]] | {"latency_ms": ms, "overrides": settings}
                    r |= {"same_delay_as_ms": same[ms]} if same[ms] != ms else {}
                    results[task.name][row] = r
                    report(row, task.name, r, mesh)
        elif matched or len(tasks) == 1:  # a compile per task
            for task in tasks:
                settings = dict(chosen)
                if matched:
                    settings["retention"] = round(
                        results[task.name]["depthcache"]["retention_rho"], 4
                    )
                cfg = rollout.make_loop_config(
                    task, model, compressor.replace(**settings), execute=args.execute
                )
                text = rollout.instruction_tokens(cfg)
                r = evaluate(cfg, params, text, args.seeds, args.seed, mesh, args.chunk)
                results[task.name][name] = r | {"overrides": settings}
                report(name, task.name, r, mesh)
        else:  # one compile for every task
            cfg = rollout.make_loop_config(
                tasks[0], model, compressor.replace(**chosen), execute=args.execute
            )
            together = evaluate_tasks(cfg, params, tasks, args.seeds, args.seed, mesh, args.chunk)
            for task, r in together.items():
                results[task][name] = r | {"overrides": chosen}
                report(name, task, r, mesh)
        written = write()
    return written if args.tasks is not None else written[args.task]


def summary_table(results: dict[str, dict[str, dict]], seeds: int) -> dict:
    """Per compressor: success per task, the mean over the tasks and its change against
    ``identity`` in percentage points, with ρ per task and its mean (the shape of the paper's
    Tables I and III). ``results`` is ``{task: {compressor: evaluate's summary}}``; a compressor
    missing on some task (a run cut short) gets no mean.

    >>> r = lambda s, rho: {"success_rate": s, "retention_rho": rho}
    >>> table = summary_table({"a": {"identity": r(1.0, 1.0), "x": r(0.5, 0.5)},
    ...                        "b": {"identity": r(0.5, 1.0), "x": r(0.5, 0.7)}}, seeds=2)
    >>> table["rows"]["x"]["mean_success"], table["rows"]["x"]["delta_pp"]
    (0.5, -25.0)
    """
    tasks = list(results)
    names = list(dict.fromkeys(n for task in tasks for n in results[task]))
    rows = {}
    for name in names:
        per = {t: results[t][name] for t in tasks if name in results[t]}
        row = {
            "success": {t: r["success_rate"] for t, r in per.items()},
            "rho": {t: r["retention_rho"] for t, r in per.items()},
            "mean_success": None,
            "mean_rho": None,
            "delta_pp": None,
        }
        if len(per) == len(tasks):
            row["mean_success"] = float(np.mean(list(row["success"].values())))
            row["mean_rho"] = float(np.mean(list(row["rho"].values())))
        rows[name] = row
    for name, row in rows.items():
        base = rows.get(reference_row(name, rows), {}).get("mean_success")
        if base is not None and row["mean_success"] is not None:
            row["delta_pp"] = round(100.0 * (row["mean_success"] - base), 2)
    return {"tasks": tasks, "seeds_per_task": seeds, "rows": rows}


def reference_row(name: str, names) -> str | None:
    """The uncompressed row ``name`` is compared with: ``identity``, or for a row under latency
    (``name@50 ms``, ``name@cpu (5.3 ms)``) the identity row at the same latency or from the same
    report (``identity@50 ms``, ``identity@cpu (5.4 ms)``); None when there is none.

    >>> reference_row("random@cpu (4.9 ms)", ["identity@cpu (5.4 ms)", "identity@h100 (20.6 ms)"])
    'identity@cpu (5.4 ms)'
    """
    if "@" not in name:
        return "identity"
    where = lambda n: n.split("@", 1)[1].split(" (")[0]  # noqa: E731
    return next((n for n in names if n.startswith("identity@") and where(n) == where(name)), None)


def render_summary(summary: dict) -> list[str]:
    """The markdown table of `summary_table`."""
    tasks = summary["tasks"]
    lines = [
        f"Success rate over {summary['seeds_per_task']} held-out seeds per task (ρ in brackets); "
        "Δ: mean success minus the uncompressed (identity) mean, in percentage points.",
        "",
        "| compressor | " + " | ".join(tasks) + " | mean SR | Δ (pp) | mean ρ |",
        "|---|" + "---|" * (len(tasks) + 3),
    ]
    fmt = lambda x, spec: "–" if x is None else format(x, spec)  # noqa: E731
    for name, row in summary["rows"].items():
        cells = [
            f"{row['success'][t]:.3f} ({row['rho'][t]:.2f})" if t in row["success"] else "–"
            for t in tasks
        ]
        delta = "–" if row["delta_pp"] is None else f"{row['delta_pp']:+.1f}"
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {fmt(row['mean_success'], '.3f')} | "
            f"{delta} | {fmt(row['mean_rho'], '.3f')} |"
        )
    return lines


def report(name: str, task: str, r: dict, mesh) -> None:
    print(
        f"{name:>20s} {task}: success {r['successes']}/{r['seeds']}, tokens/call "
        f"{r['tokens_per_call_mean']:.1f} (rho {r['retention_rho']:.3f}), compile "
        f"{r['compile_s']:.1f} s, run {r['run_s']:.1f} s "
        f"({r['episodes_per_s']:.2f} episodes/s on {mesh.size} device(s))",
        flush=True,
    )
    stages = r.get("stages")
    if stages and stages["merging_share"] + stages["warmup_share"] > 0:
        print(
            f"{'':>20s} stages: warmup {stages['warmup_share']:.2f}, merging "
            f"{stages['merging_share']:.2f}, steady primary rho {_seconds(stages['steady_primary_rho'])}, "
            f"re-inits/ep {stages['reinits_per_episode']:.2f}, restores/ep "
            f"{stages['restores_per_episode']:.2f}, wrist Merge {stages['aux_merge_share']:.2f}",
            flush=True,
        )


def _seconds(value) -> str:
    return "–" if value is None else f"{value:.2f}"


def _jerk(row: dict) -> str:
    """The jerk cell: boundary and every-step means (older records have neither)."""
    cells = [row.get(k) for k in ("boundary_jerk_mean", "jerk_mean")]
    return ", ".join("–" if c is None else f"{c:.1f}" for c in cells)


def write_task(args, argv, task, model, note, overrides, results: dict, mesh, num_tokens) -> dict:
    """``eval_success_<task>_<device>[_x<N>].{json,md}`` for one task; returns its record."""
    device = jax.devices()[0]
    names = list(results)
    result = {
        **run_record("eval_success", __file__, argv),
        "devices": mesh.size,
        "processes": jax.process_count(),
        "task": task.name,
        "instruction": task.instruction,
        "policy": model.name,
        "weights": note,
        "execute": args.execute,
        "compressor_overrides": overrides,
        "num_tokens_total": num_tokens,
        "results": results,
    }
    tag = device_tag(device)
    tag += f"_x{mesh.size}" if mesh.size > 1 else ""
    stem = os.path.join(args.out, f"eval_success_{task.name}_{tag}")
    lines = [
        f"# eval_success: {task.name} on {device.device_kind}",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {mesh.size} x {device.device_kind} ({device.platform}), jax {jax.__version__}; "
        f"seeds split over the devices ({results[names[0]]['per_device_batch']} per device in "
        f"vmaps of {results[names[0]]['chunk']}, {results[names[0]]['padding_envs']} padding "
        "env(s) dropped)",
        f"- date: {result['date']}",
        f"- policy: {model.name}; {note}",
        f"- {num_tokens} image tokens uncompressed; {args.execute} actions per model call",
        "",
        "Success over episode 0 of every seed, with its 95 % Wilson interval; re-inits: eq. (4) "
        "firings per episode; chunk Δ: mean |a| change between consecutive chunks' overlap; "
        "jerk: mean ‖jerk‖ of the executed commands at the chunk boundaries, and over every step "
        "(m/s³, `depthcache_jax.smoothness`); "
        "completion: simulated seconds to success (successful seeds), recovery: simulated seconds "
        "from the push to the grasp (perturb); `name@X ms`: the world kept going X ms per model "
        f"call ({args.latency_mode}; docs/latency.md), `name@TAG (X ms)`: the compressor's own "
        "policy time in the TAG bench_latency report; latencies that wait the same number of "
        "control steps share one rollout. "
        "Compile and run times marked * are one call shared by several tasks (--tasks).",
        "",
        "| compressor | settings | success | 95 % CI | tokens/call | ρ | re-inits/ep | chunk Δ | "
        "jerk (boundary, all) | completion s (median, p90) | recovery s (median) | compile s | "
        "run s | episodes/s | ms/call/env |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        settings = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "default"
        low, high = r["success_ci95"]
        shared = "*" if r.get("tasks_in_compile", 1) > 1 else ""
        lines.append(
            f"| {name} | {settings} | {r['successes']}/{r['seeds']} ({r['success_rate']:.2f}) | "
            f"[{low:.2f}, {high:.2f}] | {r['tokens_per_call_mean']:.1f} | "
            f"{r['retention_rho']:.3f} | {r['reinits_per_episode']:.2f} | "
            f"{r['chunk_change']:.3f} | {_jerk(r)} | {_seconds(r['completion_s_median'])}, "
            f"{_seconds(r['completion_s_p90'])} | {_seconds(r['recovery_s_median'])} | "
            f"{r['compile_s']:.1f}{shared} | {r['run_s']:.1f}{shared} | "
            f"{r['episodes_per_s']:.2f} | {r['ms_per_call_per_env']:.2f} |"
        )
    lines += [
        "",
        "Stages over episode 0 of every seed (docs/diagnostics.md): shares of the calls in warmup, "
        "merging and steady state (merging, every region past its eq. (2) ramp, none restored); "
        "the primary view's ρ over all calls and over steady calls; eq. (4) re-inits and eq. (3) "
        "restores per episode; the share of calls with the wrist view merged; |P| and |P_att| "
        "over merging calls.",
        "",
        "| compressor | warmup | merging | steady | primary ρ | steady primary ρ | re-inits/ep | "
        "restores/ep | wrist Merge | abs(P) | abs(P_att) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *(stage_row(name, r.get("stages")) for name, r in results.items()),
    ]
    write_results(stem, result, lines)
    return result


if __name__ == "__main__":
    main()
