"""The deployment loop: Python over model calls, jitted pieces, the model on *compacted* tokens.

`rollout` keeps every buffer at full capacity (N slots with a mask), which is what ``lax.scan`` and
``vmap`` need, but the language model then does the same work whatever the compressor keeps. Here
each call reads the valid-token count on the host, picks the smallest static capacity ("bucket")
``>= count`` (`select_bucket`), gathers the valid tokens into it (`compact`, raster order, position
ids kept) and runs the model on that shorter sequence. The model compiles once per bucket seen;
with the default buckets (`make_buckets`: 1/2, 5/8, 3/4, 7/8 and all of N) that is at most five.

The pieces, each jitted once per static config (and bucket): `observe` (render + encode → Frame),
`compress` (the compressor step), `act_compact` (compact + model), `finish` (execute the first k
actions in MJX, records, auto-reset). Rendering, physics and the model do not depend on which
compressor runs (the model only on whether it prunes), so their compiles are shared across
compressors. The sampling noise is drawn from the same keys as
`rollout`'s, so on the same inputs both paths give the same actions up to float rounding.

Reported per run (`DeployStats`): compiles per piece and bucket, the cost of reading the count on
the host, the padding waste Σ(bucket − count)/Σ bucket, per-call latencies, and the non-finite image
tokens the compressor replaced (`Reduced.num_nonfinite`, read in the same transfer as the count).

Latency (issue 28, `rollout`'s ``latency_mode``): a `latency.Latency` given to `run_deployment`
works as in `rollout`. With ``measured_latency=True`` each call's wait is instead the policy time
this call really took on this device (compressor + count read + compact + model, ms), converted
at the sim's control rate (`latency.steps_for_ms`): the world runs while the model thinks, as on a
robot. A call that compiled something is timed once more on the same inputs, so a compile never
counts as latency. Wall-clock time is not reproducible bit for bit: give a number of ms for that.

Example:
  >>> records, stats = run_deployment(cfg, params, text, jax.random.key(0))  # doctest: +SKIP
  >>> stats.summary()["model_compiles"]                                        # doctest: +SKIP
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from depthcache_jax import compressors, latency
from depthcache_jax.compact import make_buckets, select_bucket
from depthcache_jax.compressors import MODEL
from depthcache_jax.model_call import compact_call
from depthcache_jax.rollout import (
    SIM_ACTION_DIM,
    LoopConfig,
    LoopState,
    StepRecord,
    act,
    advance,
    call_delay,
    call_spec,
    execute_call,
    init_loop,
    model_tokens,
    observe_frame,
    prompt_text,
    rtc_guidance,
    sampling_key,
)
from depthcache_jax.types import Reduced

#: Traces per jitted piece (``"act_compact/<bucket>"`` per bucket).
TRACES: collections.Counter[str] = collections.Counter()

#: XLA backend compiles seen in this process (all of them, eager ops included) and their seconds.
#: A trace count alone can miss a compile: jit re-lowers without re-tracing when only an input's
#: placement changes, so the deployment loop reports both.
BACKEND_COMPILES = {"count": 0, "seconds": 0.0}


def _on_duration_event(event: str, duration: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        BACKEND_COMPILES["count"] += 1
        BACKEND_COMPILES["seconds"] += duration


jax.monitoring.register_event_duration_secs_listener(_on_duration_event)


def _canonical(cfg: LoopConfig, keep_compressor: bool = False) -> LoopConfig:
    """``cfg`` with the parts a piece does not read normalised, so runs with different
    compressors share that piece's compile (rendering and physics do not depend on the
    compressor; the model only on whether it prunes). Only the book-keeping (``keep_compressor``)
    reads the episode length; the other pieces share their compiles across episode lengths."""
    compressor = cfg.compressor
    if not keep_compressor:
        compressor = compressors.get("identity", views=cfg.compressor.views)
    episode_calls = cfg.episode_calls if keep_compressor else None
    return dataclasses.replace(cfg, compressor=compressor, num_calls=1, episode_calls=episode_calls)


def _model_config(cfg: LoopConfig) -> LoopConfig:
    model_cfg = _canonical(cfg, keep_compressor=cfg.compressor.kind == MODEL)
    return dataclasses.replace(model_cfg, episode_calls=None)  # the model never reads it


@functools.partial(jax.jit, static_argnums=0)
def _observe(cfg: LoopConfig, params, loop: LoopState):
    TRACES["observe"] += 1
    frame, obs = observe_frame(cfg, params, loop)
    return frame, obs.rgb, obs.carrying


def observe(cfg: LoopConfig, params, loop: LoopState):
    """Render both cameras and encode them: ``(frame, rgb per camera, carrying)``."""
    return _observe(_canonical(cfg), params, loop)


_write_state = jax.jit(prompt_text, static_argnums=0)


def _prompt(model, text, env):
    """`rollout.prompt_text`, jitted; a model without state tokens gets ``text`` (no dispatch)."""
    return _write_state(model, text, env) if model.state_tokens else text


@functools.partial(jax.jit, static_argnums=0)
def compress(cfg: LoopConfig, compressor_state, frame):
    """The compressor's step alone (timed separately: the compressor overhead)."""
    TRACES["compress"] += 1
    return cfg.compressor.step(compressor_state, frame)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _act_compact(cfg: LoopConfig, params, text, reduced: Reduced, capacity: int, key, guidance):
    TRACES[f"act_compact/{capacity}"] += 1
    actions, attention, kept, used = compact_call(
        call_spec(cfg), params, text, reduced, capacity, key, guidance
    )
    return actions[:, :SIM_ACTION_DIM], attention, kept, used


def act_compact(cfg: LoopConfig, params, text, reduced: Reduced, capacity: int, key, guidance=None):
    """`compact` into ``capacity`` slots, then the model call on them (`model_call.compact_call`;
    with ``guidance``, a `models.RTCGuidance`, the call samples with Real-Time Chunking).

    Returns `rollout.act`'s ``(chunk [H, 7], attention [N], kept [N], num_tokens)``.
    """
    return _act_compact(_model_config(cfg), params, text, reduced, int(capacity), key, guidance)


@functools.partial(jax.jit, static_argnums=0)
def _rtc_plan(cfg: LoopConfig, loop: LoopState, mask, delay):
    """RTC's ``d`` for this call (``delay``, or when None the loop's latency on the image tokens
    the model will see on the compressor's ``mask``, `rollout.model_tokens`) and the guidance it
    inpaints onto (`rollout.rtc_guidance`)."""
    TRACES["rtc_plan"] += 1
    if delay is None:
        delay = call_delay(cfg, loop.clock, model_tokens(cfg, mask))
    delay = jnp.asarray(delay, jnp.int32)
    return delay, rtc_guidance(cfg, loop.chunk, loop.clock.cursor, delay)


@functools.partial(jax.jit, static_argnums=0)
def _act_masked(cfg: LoopConfig, params, text, reduced: Reduced, key):
    TRACES["act_masked"] += 1
    return act(
        cfg, params, text, reduced.tokens, reduced.mask, reduced.positions, reduced.sizes, key
    )


def act_masked(cfg: LoopConfig, params, text, reduced: Reduced, key):
    """The fixed-capacity reference: the model on all N slots with the compressor's mask."""
    return _act_masked(_model_config(cfg), params, text, reduced, key)


@functools.partial(jax.jit, static_argnums=0)
def _execute(cfg: LoopConfig, env, clock, previous, chunk, count, delay):
    TRACES["execute"] += 1
    return execute_call(cfg, env, clock, previous, chunk, count, delay)


@functools.partial(jax.jit, static_argnums=0)
def _advance(
    cfg: LoopConfig,
    loop,
    compressor_state,
    chunk,
    attention,
    env,
    success,
    kept,
    count,
    carrying,
    clock,
    delay,
    reduced=None,
):
    TRACES["advance"] += 1
    return advance(
        cfg,
        loop,
        compressor_state,
        chunk,
        attention,
        env,
        success,
        kept,
        count,
        carrying,
        clock,
        delay,
        reduced,
    )


@functools.partial(jax.jit, static_argnums=0)
def _init_loop(cfg: LoopConfig, key, lat=None):
    TRACES["init"] += 1
    return init_loop(cfg, key, lat=lat)


def finish(
    cfg: LoopConfig,
    loop,
    compressor_state,
    chunk,
    attention,
    kept,
    count,
    carrying,
    delay=None,
    reduced=None,
):
    """The call's wait and its first k actions in MJX (`rollout.execute_call`), the record, the
    auto-reset when the episode ends. ``delay``: this call's wait in control steps (default from
    the loop's `latency.Latency`); ``reduced``: the compressor's output (the record's
    diagnostics)."""
    delay = None if delay is None else jnp.asarray(delay, jnp.int32)
    env, success, clock, delay = _execute(
        _canonical(cfg), loop.env, loop.clock, loop.chunk, chunk, count, delay
    )
    return _advance(
        _canonical(cfg, keep_compressor=True),
        loop,
        compressor_state,
        chunk,
        attention,
        env,
        success,
        kept,
        count,
        carrying,
        clock,
        delay,
        reduced,
    )


@dataclasses.dataclass
class DeployStats:
    """Per-call measurements of a deployment run (host-side lists, one entry per call).

    Attributes:
      counts: valid tokens the compressor produced.
      nonfinite: non-finite image tokens the compressor replaced (`Reduced.num_nonfinite`).
      buckets: the capacity the model ran on.
      observe_ms / compress_ms / read_ms / model_ms / physics_ms / total_ms: wall time of render +
        encode, the compressor step, reading the count on the host (after the compressor finished:
        the transfer and sync alone), compact + model, MJX + book-keeping, and the whole call.
      traces: traces per jitted piece during the run (``TRACES`` difference).
      compiles: XLA backend compiles per call (0 once every piece and bucket is compiled).
      compile_s: seconds of backend compilation per call.
      policy_ms: compressor + count read + model of each call (timed again without its compiles
        where it compiled), the latency a measured run waits (``measured_latency``).
      delays: control steps the world ran while each call's model thought (0: latency off).
    """

    counts: list[int] = dataclasses.field(default_factory=list)
    nonfinite: list[int] = dataclasses.field(default_factory=list)
    buckets: list[int] = dataclasses.field(default_factory=list)
    observe_ms: list[float] = dataclasses.field(default_factory=list)
    compress_ms: list[float] = dataclasses.field(default_factory=list)
    read_ms: list[float] = dataclasses.field(default_factory=list)
    model_ms: list[float] = dataclasses.field(default_factory=list)
    physics_ms: list[float] = dataclasses.field(default_factory=list)
    total_ms: list[float] = dataclasses.field(default_factory=list)
    traces: dict[str, int] = dataclasses.field(default_factory=dict)
    compiles: list[int] = dataclasses.field(default_factory=list)
    compile_s: list[float] = dataclasses.field(default_factory=list)
    policy_ms: list[float] = dataclasses.field(default_factory=list)
    delays: list[int] = dataclasses.field(default_factory=list)

    def padding_waste(self) -> float:
        """Σ(bucket − count) / Σ bucket: the share of the model's image slots that were padding."""
        total = sum(self.buckets)
        return float(sum(b - c for b, c in zip(self.buckets, self.counts, strict=True)) / total)

    def summary(self, skip: int = 1) -> dict:
        """Medians over the calls (the first ``skip`` calls, which compile, are left out)."""

        def median(values):
            use = values[skip:] if len(values) > skip else values
            return float(np.median(use)) if use else float("nan")

        return {
            "calls": len(self.counts),
            "tokens_mean": float(np.mean(self.counts)) if self.counts else float("nan"),
            "nonfinite_tokens": int(sum(self.nonfinite)),
            "calls_with_nonfinite": int(sum(1 for n in self.nonfinite if n)),
            "buckets_used": sorted(set(self.buckets)),
            "model_compiles": sum(v for k, v in self.traces.items() if k.startswith("act_compact")),
            "traces": dict(self.traces),
            "backend_compiles": int(sum(self.compiles)),
            "compile_s": float(sum(self.compile_s)),
            "calls_that_compiled": [i for i, c in enumerate(self.compiles) if c],
            "padding_waste": self.padding_waste() if self.buckets else float("nan"),
            "read_count_ms_median": median(self.read_ms),
            "observe_ms_median": median(self.observe_ms),
            "compress_ms_median": median(self.compress_ms),
            "model_ms_median": median(self.model_ms),
            "physics_ms_median": median(self.physics_ms),
            "call_ms_median": median(self.total_ms),
            "policy_ms_median": median(self.policy_ms),
            "delay_steps_mean": float(np.mean(self.delays)) if self.delays else float("nan"),
        }


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def deploy_step(
    cfg: LoopConfig,
    params,
    text,
    loop: LoopState,
    buckets: Sequence[int],
    stats: DeployStats | None = None,
    measured_latency: bool = False,
    rtc_delay: int | None = None,
) -> tuple[LoopState, StepRecord, dict]:
    """One model call of the deployment loop.

    With ``measured_latency`` (a ``cfg.latency_mode`` other than ``"off"``) the call's wait is its
    own policy time (module docstring); otherwise the loop's `latency.Latency` gives it.

    In ``"rtc"`` the call samples with Real-Time Chunking, guided onto the previous chunk from the
    robot's cursor with ``d`` frozen actions (`rollout.rtc_guidance`). ``d`` is needed before the
    call: the loop's latency on the tokens the model will see, as in `rollout`; with
    ``measured_latency``, ``rtc_delay`` (the wait a recent call measured, as a robot estimates it;
    `run_deployment` passes the previous call's). The world then waits the call's measured time,
    which may differ from the ``d`` the guidance froze.

    Returns:
      ``(next loop state, record, extras)``; ``extras`` holds this call's ``reduced``,
      ``compressor_state`` (after the step), ``rgb``, ``bucket`` and ``nonfinite`` (the count of
      replaced non-finite tokens) for figures and reports.
    """
    compiles_before = dict(BACKEND_COMPILES)
    start = time.perf_counter()
    frame, rgb, carrying = jax.block_until_ready(observe(cfg, params, loop))
    observed = time.perf_counter()
    reduced, compressor_state = jax.block_until_ready(compress(cfg, loop.compressor, frame))
    compressed = time.perf_counter()
    # The one host sync the bucket choice needs (the non-finite count rides along).
    count, nonfinite = (int(x) for x in jax.device_get((reduced.num_tokens, reduced.num_nonfinite)))
    read = time.perf_counter()
    bucket = select_bucket(count, buckets)
    prompt = _prompt(cfg.model, text, loop.env)
    delay, guidance = None, None
    if cfg.latency_mode == "rtc":
        planned = rtc_delay if measured_latency else None
        delay, guidance = _rtc_plan(cfg, loop, reduced.mask, planned)
    chunk, attention, kept, used = jax.block_until_ready(
        act_compact(cfg, params, prompt, reduced, bucket, sampling_key(loop), guidance)
    )
    acted = time.perf_counter()
    policy_ms = (acted - observed) * 1e3
    if BACKEND_COMPILES["count"] != compiles_before["count"]:
        policy_ms = _policy_ms(cfg, params, prompt, loop, frame, buckets, guidance)
    if measured_latency:
        delay = latency.steps_for_ms(policy_ms, cfg.task.control_dt)
    loop_next, record = jax.block_until_ready(
        finish(cfg, loop, compressor_state, chunk, attention, kept, used, carrying, delay, reduced)
    )
    if stats is not None:
        stats.counts.append(count)
        stats.nonfinite.append(nonfinite)
        stats.buckets.append(bucket)
        stats.observe_ms.append((observed - start) * 1e3)
        stats.compress_ms.append((compressed - observed) * 1e3)
        stats.read_ms.append((read - compressed) * 1e3)
        stats.model_ms.append((acted - read) * 1e3)
        stats.physics_ms.append(_ms(acted))
        stats.total_ms.append(_ms(start))
        stats.compiles.append(BACKEND_COMPILES["count"] - compiles_before["count"])
        stats.compile_s.append(BACKEND_COMPILES["seconds"] - compiles_before["seconds"])
        stats.policy_ms.append(policy_ms)
        stats.delays.append(int(record.delay))
    extras = {
        "reduced": reduced,
        "compressor_state": compressor_state,
        "rgb": rgb,
        "bucket": bucket,
        "nonfinite": nonfinite,
    }
    return loop_next, record, extras


def _policy_ms(
    cfg: LoopConfig, params, text, loop: LoopState, frame, buckets, guidance=None
) -> float:
    """The policy time of one call without compiles: compressor, count read, compact + model
    again on the same (now compiled) inputs (ms)."""
    start = time.perf_counter()
    reduced, _ = jax.block_until_ready(compress(cfg, loop.compressor, frame))
    count = int(jax.device_get(reduced.num_tokens))
    capacity = select_bucket(count, buckets)
    jax.block_until_ready(
        act_compact(cfg, params, text, reduced, capacity, sampling_key(loop), guidance)
    )
    return _ms(start)


def run_deployment(
    cfg: LoopConfig,
    params,
    text,
    key: jax.Array,
    *,
    num_calls: int | None = None,
    buckets: Sequence[int] | None = None,
    on_call: Callable[[int, StepRecord, dict], None] | None = None,
    until_episodes: int | None = None,
    lat: latency.Latency | None = None,
    measured_latency: bool = False,
) -> tuple[list[StepRecord], DeployStats]:
    """Runs the deployment loop for ``num_calls`` calls (default ``cfg.num_calls``).

    Args:
      cfg, params, text, key: as for `rollout`.
      num_calls: model calls to make.
      buckets: the static capacities; default `make_buckets(N)` (always includes N, so no valid
        token is ever dropped).
      on_call: called after each call with ``(index, record, extras)`` (progress bars, figures).
      until_episodes: stop once this many episodes have ended.
      lat: each call's `latency.Latency` (a ``cfg.latency_mode`` other than ``"off"``).
      measured_latency: each call waits its own measured policy time instead (module docstring).

    Returns:
      ``(records, stats)``: one host-side `StepRecord` per call and the `DeployStats`.
    """
    buckets = tuple(make_buckets(cfg.num_tokens) if buckets is None else buckets)
    if max(buckets) < cfg.num_tokens:
        raise ValueError(
            f"run_deployment: the largest bucket {max(buckets)} is below N={cfg.num_tokens}; "
            "valid tokens could not fit"
        )
    before = collections.Counter(TRACES)
    stats = DeployStats()
    # Built by jit like every later state, so the first call's inputs are placed as the later
    # calls' are (an eagerly built state made the second call compile everything once more).
    if measured_latency and (lat is not None or cfg.latency_mode == "off"):
        raise ValueError(
            "run_deployment: measured_latency needs a LoopConfig.latency_mode of 'sync', "
            f"'async' or 'rtc' (got {cfg.latency_mode!r}) and no lat"
        )
    loop = _init_loop(cfg, key, lat)
    records = []
    ended = 0
    # The previous call's measured wait: the next RTC call's estimate of d. The first call has
    # nothing queued (no guidance whatever d is); an int from the start keeps `_rtc_plan` at one
    # compile (None, then an int, would trace it twice).
    last_delay = 0
    for index in range(cfg.num_calls if num_calls is None else num_calls):
        loop, record, extras = deploy_step(
            cfg, params, text, loop, buckets, stats, measured_latency, last_delay
        )
        record = jax.device_get(record)
        last_delay = int(record.delay)
        records.append(record)
        if on_call is not None:
            on_call(index, record, extras)
        ended += int(record.done)
        if until_episodes is not None and ended >= until_episodes:
            break
    stats.traces = {k: TRACES[k] - before.get(k, 0) for k in TRACES if TRACES[k] > before.get(k, 0)}
    return records, stats
