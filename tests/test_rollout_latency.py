"""The latency-aware loop (issue 28): the world keeps going while the model thinks.

Tiny config, identity compressor, 5 calls of 2-call episodes. Compiles dominate on CPU, so each
jitted function is built once per module: the frozen-world ("off") rollout, the "sync", "async"
and "rtc" rollouts (each vmapped over environments and latencies, reused for several latencies),
the "rtc" rollout with hard masking (d = 0 must be the frozen world there), one `execute_call` per
mode and one `task.step` for the step-by-step references.
"""

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import functools  # noqa: E402
import json  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from depthcache_jax import latency, models, sim, smoothness  # noqa: E402
from depthcache_jax.models import rtc  # noqa: E402
from depthcache_jax.models.config import tiny_config  # noqa: E402
from depthcache_jax.rollout import (  # noqa: E402
    StepRecord,
    episode_stats,
    execute_call,
    fresh_actions,
    init_clock,
    instruction_tokens,
    make_loop_config,
    rollout,
    rtc_guidance,
    wait_actions,
)

RESOLUTION = 32
CALLS = 5
EXECUTE = 5
HORIZON = 10

# ---- the latency model (host side, no compile of the loop) ------------------------------------


def test_delay_steps_from_each_source():
    dt = 0.05  # 20 Hz: 50 ms a control step
    assert int(latency.delay_steps(latency.zero(), 32, dt)) == 0
    assert int(latency.delay_steps(latency.fixed_steps(3), 32, dt)) == 3
    # ⌈ms / 50⌉: the first control tick at or after the chunk arrives; an exact multiple is not
    # rounded up by float error.
    for ms, steps in [(1.0, 1), (49.9, 1), (50.0, 1), (50.1, 2), (100.0, 2), (120.0, 3)]:
        assert int(latency.delay_steps(latency.fixed_ms(ms), 32, dt)) == steps, ms
        assert latency.steps_for_ms(ms, dt) == steps, ms
    linear = latency.linear(10.0, 2.5)  # 10 + 2.5 · tokens ms
    assert int(latency.delay_steps(linear, 16, dt)) == 1  # 50 ms
    assert int(latency.delay_steps(linear, 32, dt)) == 2  # 90 ms
    assert int(latency.delay_steps(latency.fixed_ms(1e9), 32, dt)) == latency.MAX_DELAY


def _sweep():
    """A hand-made bench_model report: e2e fast rows on the line 4 + 0.03 · L ms, plus noise rows
    the filters must leave out."""
    rows = [
        {"part": "e2e", "runtime": "fast", "horizon": 10, "length": n, "latency_ms": 4 + 0.03 * n}
        for n in (276, 320, 532, 968)
    ]
    rows += [
        {"part": "e2e", "runtime": "reference", "horizon": 10, "length": 532, "latency_ms": 99.0},
        {"part": "e2e", "runtime": "fast", "horizon": 50, "length": 532, "latency_ms": 99.0},
        {"part": "prefix", "runtime": "fast", "horizon": 10, "length": 532, "latency_ms": 99.0},
    ]
    return {"meta": {"device": "cpu"}, "rows": rows}


def test_fit_tokens_ms_recovers_the_line_of_a_sweep(tmp_path):
    a, b = latency.fit_tokens_ms(_sweep())
    np.testing.assert_allclose([a, b], [4.0, 0.03], rtol=1e-9, atol=1e-9)
    path = tmp_path / "bench_model.json"
    path.write_text(json.dumps(_sweep()))
    assert latency.fit_tokens_ms(path) == pytest.approx((a, b))
    # A loop with 20 text tokens waits a + b (20 + image tokens) ms.
    lat = latency.linear(a + b * 20, b)
    assert float(latency.call_ms(lat, 512)) == pytest.approx(4 + 0.03 * 532, rel=1e-6)
    with pytest.raises(ValueError, match="distinct 'length'.*part='prefix'"):
        latency.fit_tokens_ms(_sweep(), part="prefix")


def test_bench_latency_ms_names_the_compressors():
    report = {
        "rows": [{"row": "lean", "policy_ms": 20.6}, {"row": "depthcache", "policy_ms": 18.4}]
    }
    assert latency.bench_latency_ms(report) == {"identity": 20.6, "depthcache": 18.4}


# ---- what the robot does while it waits (pure selection, then in MJX) -------------------------


@pytest.fixture(scope="module")
def configs():
    model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    make = functools.partial(
        make_loop_config,
        "perturb",
        model,
        "identity",
        num_calls=CALLS,
        resolution=RESOLUTION,
        episode_calls=2,
        execute=EXECUTE,
    )
    out = {mode: make(latency_mode=mode) for mode in ("off", "sync", "async", "rtc")}
    out["rtc_zeros"] = make(latency_mode="rtc", rtc_schedule="zeros")
    return out


def _chunks():
    previous = jnp.arange(HORIZON * 7, dtype=jnp.float32).reshape(HORIZON, 7) / 100 - 0.3
    return previous, 0.5 - previous


def test_wait_and_fresh_actions_select_the_queue(configs):
    previous, chunk = _chunks()
    hold = np.full(7, np.nan)
    # sync: hold throughout the wait, then the new chunk from its start.
    queue, start = wait_actions(configs["sync"], previous, 3)
    assert int(start) == HORIZON and np.isnan(queue[HORIZON]).all()
    np.testing.assert_array_equal(fresh_actions(configs["sync"], chunk, 4), chunk[:EXECUTE])
    # async: the previous chunk from the cursor on, the hold action past its end ...
    queue, start = wait_actions(configs["async"], previous, 8)
    picked = [queue[min(int(start) + i, HORIZON)] for i in range(4)]
    np.testing.assert_array_equal(
        np.stack(picked), np.stack([previous[8], previous[9], hold, hold])
    )
    # ... then the new chunk from index d; past its end (d + execute > H) the robot holds.
    np.testing.assert_array_equal(fresh_actions(configs["async"], chunk, 2), chunk[2:7])
    late = np.asarray(fresh_actions(configs["async"], chunk, 7))
    np.testing.assert_array_equal(late[:3], chunk[7:10])
    assert np.isnan(late[3:]).all()
    # rtc: the wait is async's; the new chunk is indexed from its start (execute_call runs
    # chunk[d:execute] of it, the first d positions having been inpainted onto the wait).
    for cursor in (3, 8):
        for got, want in zip(
            wait_actions(configs["rtc"], previous, cursor),
            wait_actions(configs["async"], previous, cursor),
            strict=True,
        ):
            np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(fresh_actions(configs["rtc"], chunk, 2), chunk[:EXECUTE])


def test_rtc_guidance_is_the_previous_chunk_from_the_cursor(configs):
    """Y's position i is what the robot executes i steps after the observation: previous[cursor
    + i], zeros past its end and in the padding dims; the mask's overlap ends where Y does."""
    cfg = configs["rtc"]
    previous, _ = _chunks()
    dims = cfg.model.action_dim
    guidance = rtc_guidance(cfg, previous, 5, 2)
    target = np.asarray(guidance.prev_chunk)
    assert target.shape == (HORIZON, dims)
    np.testing.assert_array_equal(target[:5, :7], previous[5:])
    np.testing.assert_array_equal(target[5:], 0.0)
    np.testing.assert_array_equal(target[:, 7:], 0.0)
    assert int(guidance.delay) == 2 and int(guidance.execution_horizon) == 5
    assert float(guidance.max_guidance_weight) == 5.0 and guidance.schedule == "exp"
    weights = np.asarray(guidance.prefix_weights(HORIZON))
    np.testing.assert_allclose(weights[:2], 1.0, rtol=1e-6)  # frozen: executed while waiting
    assert 0 < weights[4] < weights[2] < 1 and (weights[5:] == 0).all()  # soft, then free
    np.testing.assert_array_equal(weights, rtc.prefix_weights(2, 5, HORIZON))
    # At an episode start (cursor H) nothing is queued: no guidance, plain sampling.
    start = rtc_guidance(cfg, previous, HORIZON, 3)
    np.testing.assert_array_equal(start.prefix_weights(HORIZON), 0.0)
    np.testing.assert_array_equal(start.prev_chunk, 0.0)
    # Hard masking with d = 0: no guidance either (the exact d = 0 case of the loop below).
    zeros = rtc_guidance(configs["rtc_zeros"], previous, 5, 0)
    np.testing.assert_array_equal(zeros.prefix_weights(HORIZON), 0.0)
    with pytest.raises(ValueError, match="rtc_schedule"):
        make_loop_config("perturb", cfg.model, "identity", latency_mode="rtc", rtc_schedule="lin")
    with pytest.raises(ValueError, match="rtc_max_guidance_weight"):
        make_loop_config(
            "perturb", cfg.model, "identity", latency_mode="rtc", rtc_max_guidance_weight=-1.0
        )


@pytest.fixture(scope="module")
def step_fn(configs):
    return jax.jit(configs["off"].task.step)


@pytest.fixture(scope="module")
def start_env(configs):
    return jax.jit(configs["off"].task.reset)(jax.random.key(3))


_execute = jax.jit(execute_call, static_argnums=0)


@pytest.mark.parametrize(
    ("mode", "cursor", "delay", "expected", "after"),
    [
        # sync: hold for d, then chunk[0:5].
        ("sync", 5, 3, ["h", "h", "h", ("c", 0), ("c", 1), ("c", 2), ("c", 3), ("c", 4)], 5),
        # async: previous[5:8] while waiting, then chunk[3:8].
        ("async", 5, 3, [("p", 5), ("p", 6), ("p", 7)] + [("c", i) for i in range(3, 8)], 8),
        # async, the previous chunk runs out after 2 steps: hold; chunk[4:9].
        ("async", 8, 4, [("p", 8), ("p", 9), "h", "h"] + [("c", i) for i in range(4, 9)], 9),
        # rtc: previous[5:8] while waiting, then chunk[3:5]: the next call observes 5 steps on.
        ("rtc", 5, 3, [("p", 5), ("p", 6), ("p", 7), ("c", 3), ("c", 4)], 5),
        # rtc, d > execute: the previous chunk (then the hold) for all 7 steps, none of the new.
        ("rtc", 5, 7, [("p", i) for i in range(5, 10)] + ["h", "h"], 7),
        # rtc at an episode start (nothing queued): hold for d, then chunk[0:5], as sync.
        ("rtc", HORIZON, 3, ["h", "h", "h"] + [("c", i) for i in range(5)], 5),
        # rtc, d = 0: chunk[0:5], as every mode.
        ("rtc", 5, 0, [("c", i) for i in range(5)], 5),
    ],
)
def test_execute_call_applies_the_wait_then_the_chunk(
    configs, step_fn, start_env, mode, cursor, delay, expected, after
):
    cfg = configs[mode]
    previous, chunk = _chunks()
    clock = init_clock(cfg).replace(cursor=jnp.asarray(cursor, jnp.int32))
    env, _, clock, used = _execute(cfg, start_env, clock, previous, chunk, 32, delay)
    assert int(used) == delay
    # The world ran exactly one control step per expected action (d + execute in sync/async) ...
    assert int(env.step) == int(start_env.step) + len(expected)
    # ... applying exactly these actions (the step-by-step reference).
    reference = start_env
    for which in expected:
        action = {"h": lambda _: jnp.full(7, jnp.nan), "p": previous.__getitem__}
        action["c"] = chunk.__getitem__
        kind, index = (which, 0) if which == "h" else which
        reference = step_fn(reference, action[kind](index))
    # The one-step jit and the loop's while/scan round MJX differently (~1e-8); one action off
    # by the chunks' 0.01 steps would move a set point by 1.5e-4 m.
    np.testing.assert_allclose(env.data.qpos, reference.data.qpos, atol=1e-6)
    np.testing.assert_allclose(env.data.ctrl, reference.data.ctrl, atol=1e-6)
    # The cursor: where the robot stands in this call's chunk.
    assert int(clock.cursor) == after
    # The jerk of the executed commands, written out over the same sequence: velocities
    # a[0:3] · POS_SCALE / dt (a hold is no motion), their second difference / dt²; the first
    # action of the new chunk is the call's boundary.
    dt = cfg.task.control_dt
    sources = {"p": np.asarray(previous), "c": np.asarray(chunk)}
    executed = [np.full(7, np.nan) if w == "h" else sources[w[0]][w[1]] for w in expected]
    v = np.nan_to_num(np.clip(np.stack(executed).astype(np.float64), -1, 1))[:, :3]
    v = v * sim.controller.POS_SCALE / dt
    jerk = np.linalg.norm(v[2:] - 2 * v[1:-1] + v[:-2], axis=1) / dt**2
    fresh = [i for i, w in enumerate(expected) if w != "h" and w[0] == "c"]
    smooth = clock.smooth
    assert int(smooth.jerk_steps) == len(expected) - 2
    np.testing.assert_allclose(float(smooth.jerk_sum), jerk.sum(), rtol=1e-5, atol=1e-3)
    at = [jerk[i - 2] for i in fresh[:1] if i >= 2]
    assert int(smooth.boundaries) == len(at)
    np.testing.assert_allclose(float(smooth.boundary_sum), sum(at), rtol=1e-5, atol=1e-3)
    assert not fresh or fresh[0] < 2 or sum(at) > 1.0  # a switch of chunks is a real jerk


def test_the_push_is_timed_by_the_world(configs, step_fn, start_env):
    """The push fires after control step PUSH_TIME_S / control_dt, whatever the robot does (here
    it holds still far from the cube), and moves the cube 2–3 cm."""
    task = configs["off"].task
    at = sim.tasks.push_step(task.scene)
    assert at == round(sim.tasks.PUSH_TIME_S / task.control_dt) == 10
    env = start_env
    cube = lambda e: np.asarray(sim.tasks.cube_positions(task.scene, e.data)[e.push_obj, :2])
    for step in range(1, at + 1):
        before = cube(env)
        env = step_fn(env, jnp.full(7, jnp.nan))
        assert bool(env.pushed) == (step >= at), step
    assert 0.02 - 1e-3 <= np.linalg.norm(cube(env) - before) <= 0.03 + 1e-3


# ---- the whole loop: d = 0 is the frozen world, d > 0 advances the sim, one compile ------------


TRACES: dict[str, int] = {}


def _counted(mode):
    def run(cfg, params, text, keys, lats):
        TRACES[mode] = TRACES.get(mode, 0) + 1  # runs once per trace
        batched = jax.vmap(rollout, in_axes=(None, None, None, 0, None, 0))
        return batched(cfg, params, text, keys, None, lats)

    return jax.jit(run, static_argnums=0)


_RUN = {mode: _counted(mode) for mode in ("sync", "async", "rtc", "rtc_zeros")}


@functools.partial(jax.jit, static_argnums=0)
def _run_off(cfg, params, text, keys):
    return jax.vmap(rollout, in_axes=(None, None, None, 0))(cfg, params, text, keys)


def _batch(*lats):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *lats)


KEYS = (1, 2)


@pytest.fixture(scope="module")
def inputs(configs):
    cfg = configs["off"]
    params = models.init_params(cfg.model, jax.random.key(0))
    text = instruction_tokens(cfg)
    keys = jnp.stack([jax.random.key(seed) for seed in KEYS])
    return params, text, keys


@pytest.fixture(scope="module")
def frozen(configs, inputs):
    return jax.device_get(_run_off(configs["off"], *inputs))


# Environment 0 waits 0 steps, environment 1 `SLOW` steps; the second call of each jitted rollout
# uses a fixed latency in ms and the tokens → ms model instead.
SLOW = 3
FIRST = (latency.zero(), latency.fixed_steps(SLOW))
SECOND = (latency.fixed_ms(120.0), latency.linear(10.0, 2.5))  # 3 and 2 steps on 32 tokens
SECOND_STEPS = (3, 2)


@pytest.fixture(scope="module")
def delayed(configs, inputs):
    out = {}
    for mode, run in _RUN.items():
        out[mode] = jax.device_get(run(configs[mode], *inputs, _batch(*FIRST)))
    return out


def _data(leaf) -> np.ndarray:
    """A leaf as comparable numbers (a PRNG key as its key data)."""
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(leaf))
    return np.asarray(leaf)


def _env(tree, index):
    return jax.tree.map(lambda x: x[index], tree)


@pytest.mark.parametrize("mode", ["sync", "async", "rtc_zeros"])
def test_zero_latency_is_the_frozen_world_bit_for_bit(frozen, delayed, mode):
    """d = 0 waits nothing; in "rtc" with hard masking its mask is then zero (docs/rtc.md: no
    guidance is plain sampling, bit for bit), so each mode's loop is the frozen world's."""
    off_state, off_records = _env(frozen[0], 0), _env(frozen[1], 0)
    state, records = _env(delayed[mode][0], 0), _env(delayed[mode][1], 0)
    for name in StepRecord.__dataclass_fields__:  # diagnostics is a pytree: leaf by leaf
        for (path, a), b in zip(
            jax.tree_util.tree_leaves_with_path(getattr(records, name)),
            jax.tree_util.tree_leaves(getattr(off_records, name)),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b, err_msg=name + jax.tree_util.keystr(path))
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(state), jax.tree_util.tree_leaves(off_state)
    ):
        np.testing.assert_array_equal(_data(a), _data(b), err_msg=jax.tree_util.keystr(path))
    np.testing.assert_array_equal(off_records.sim_step, [5, 10, 5, 10, 5])
    np.testing.assert_array_equal(off_records.delay, 0)


def _steps_per_call(records) -> np.ndarray:
    """Control steps each call ran (the sim's counter restarts at an episode's reset)."""
    steps = np.asarray(records.sim_step)
    starts = np.concatenate([[True], np.asarray(records.done)[:-1]])
    return np.where(starts, steps, steps - np.roll(steps, 1))


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_latency_advances_the_world_by_d_steps_per_call(configs, delayed, mode):
    records = _env(delayed[mode][1], 1)  # environment 1: d = SLOW
    np.testing.assert_array_equal(records.delay, SLOW)
    np.testing.assert_array_equal(_steps_per_call(records), SLOW + EXECUTE)
    # The episode's budget is simulated time (2 calls · 5 steps): at 8 steps a call it ends after
    # the second call (16 >= 10), as without latency, but a 6-step latency would end it after one.
    np.testing.assert_array_equal(records.done, [False, True, False, True, False])
    # The push comes at the same simulated time as in the frozen world (step 10), i.e. during the
    # episode's second call rather than at its end.
    push = sim.tasks.push_step(configs[mode].task.scene)
    np.testing.assert_array_equal(records.push_step, [-1, push, -1, push, -1])
    # The wait changed what happened: the delayed environment differs from the undelayed one.
    zero = _env(delayed[mode][1], 0)
    assert not np.array_equal(zero.sim_step, records.sim_step)


def _rtc_steps(delay: int) -> list[int]:
    """Control steps per call of an "rtc" environment (2-call episodes): an episode's first call
    holds for d, then executes 5; the second runs the previous chunk while waiting and executes
    the new one up to position 5, max(5, d) steps in all."""
    return [delay + EXECUTE, max(EXECUTE, delay)] * 2 + [delay + EXECUTE]


@pytest.mark.parametrize("mode", ["sync", "async", "rtc"])
def test_one_compile_serves_several_latencies(configs, inputs, delayed, mode):
    assert TRACES[mode] == 1
    _, records = jax.device_get(_RUN[mode](configs[mode], *inputs, _batch(*SECOND)))
    assert TRACES[mode] == 1  # fixed ms and the tokens → ms model: no new trace
    for env, steps in enumerate(SECOND_STEPS):
        rec = _env(records, env)
        np.testing.assert_array_equal(rec.delay, steps)
        expected = _rtc_steps(steps) if mode == "rtc" else steps + EXECUTE
        np.testing.assert_array_equal(_steps_per_call(rec), expected)


@pytest.mark.parametrize("mode", ["rtc", "rtc_zeros"])
def test_rtc_keeps_the_robot_moving_while_the_model_thinks(configs, delayed, mode):
    records = _env(delayed[mode][1], 1)  # environment 1: d = SLOW
    np.testing.assert_array_equal(records.delay, SLOW)
    np.testing.assert_array_equal(_steps_per_call(records), _rtc_steps(SLOW))
    # The budget (10 steps) ends each episode after its second call (8 + 5 = 13 steps), and the
    # push fires at step 10, in that call.
    np.testing.assert_array_equal(records.done, [False, True, False, True, False])
    push = sim.tasks.push_step(configs[mode].task.scene)
    np.testing.assert_array_equal(records.push_step, [-1, push, -1, push, -1])


def test_rtc_at_zero_latency_guides_the_overlap_after_an_episode_start(frozen, delayed):
    """With the paper's soft mask, d = 0 still pulls a call's chunk towards the previous chunk's
    overlap (the mask is 0 only at an episode start): the episodes' first calls are the frozen
    world's bit for bit, their second calls are not."""
    off, guided = _env(frozen[1], 0), _env(delayed["rtc"][1], 0)
    np.testing.assert_array_equal(guided.delay, 0)
    np.testing.assert_array_equal(guided.sim_step, off.sim_step)  # chunk[0:5] a call, as off
    for call in (0, 2, 4):  # episode starts: cursor H, no guidance
        np.testing.assert_array_equal(guided.actions[call], off.actions[call], err_msg=call)
    for call in (1, 3):
        assert np.abs(guided.actions[call] - off.actions[call]).max() > 1e-3, call


def _frozen_gap(records, calls=(1, 3)) -> float:
    """Mean |a| between a second call's first SLOW actions and the previous chunk's positions
    5 .. 5 + SLOW (what the robot executed while that call's model thought)."""
    actions = np.asarray(records.actions)
    gaps = [
        np.abs(actions[c, :SLOW] - actions[c - 1, EXECUTE : EXECUTE + SLOW]).mean() for c in calls
    ]
    return float(np.mean(gaps))


def test_rtc_inpaints_the_actions_executed_while_waiting(delayed):
    """The d frozen actions of an "rtc" chunk follow the previous chunk's; unguided (async), the
    same positions of the tiny random model's chunks are far apart."""
    gaps = {mode: _frozen_gap(_env(delayed[mode][1], 1)) for mode in ("async", "rtc", "rtc_zeros")}
    print(f"\nfrozen-action gap at d={SLOW}: {gaps}")
    assert gaps["rtc"] < 0.5 * gaps["async"], gaps
    assert gaps["rtc_zeros"] < 0.5 * gaps["async"], gaps


def test_the_deployment_loop_runs_rtc_as_the_rollout_does(configs, inputs, delayed):
    """`deploy.run_deployment` in "rtc" (compacted tokens, Python over calls) waits, guides and
    executes as `rollout` does: the same d, steps and (up to the two programs' rounding) chunks,
    so the frozen actions follow the previous chunk there too."""
    from depthcache_jax import deploy

    params, text, keys = inputs
    records, stats = deploy.run_deployment(
        configs["rtc"], params, text, keys[1], num_calls=CALLS, lat=latency.fixed_steps(SLOW)
    )
    deployed = jax.tree.map(lambda *xs: np.stack(xs), *records)
    want = _env(delayed["rtc"][1], 1)
    np.testing.assert_array_equal(deployed.delay, SLOW)
    np.testing.assert_array_equal(deployed.sim_step, want.sim_step)
    np.testing.assert_allclose(deployed.actions, want.actions, atol=1e-4)
    assert _frozen_gap(deployed) < 0.5 * _frozen_gap(_env(delayed["async"][1], 1))
    np.testing.assert_allclose(
        deployed.smooth.boundary_sum, want.smooth.boundary_sum, rtol=1e-3, atol=1e-2
    )
    assert stats.traces["rtc_plan"] == 1  # one compile for every call


def test_async_and_sync_differ_in_what_the_robot_does(delayed):
    (sync_state, sync), (async_state, asynchronous) = (
        (_env(delayed[mode][0], 1), _env(delayed[mode][1], 1)) for mode in ("sync", "async")
    )
    np.testing.assert_array_equal(sync.sim_step, asynchronous.sim_step)
    # The first call sees the same first frame, so it predicts the same chunk (up to the two
    # programs' rounding); both hold while waiting, nothing being queued yet ...
    np.testing.assert_allclose(sync.actions[0], asynchronous.actions[0], atol=1e-5)
    # ... but then async executes chunk[d:d + 5], sync chunk[0:5]: the robots end up elsewhere
    # (the final state is one call into episode 2, after the same 3-step hold).
    sync_hand, async_hand = sync_state.env.data.qpos[:3], async_state.env.data.qpos[:3]
    assert np.abs(sync_hand - async_hand).max() > 1e-4, (sync_hand, async_hand)


def test_episode_stats_in_simulated_seconds():
    never = -1
    records = StepRecord(
        num_tokens=np.full(5, 32),
        kept=np.ones((5, 32), bool),
        actions=np.zeros((5, HORIZON, 7)),
        gripper=np.zeros(5),
        carrying=np.zeros(5, bool),
        success=np.array([False, False, True, False, False]),
        done=np.array([False, False, True, False, True]),
        episode=np.array([0, 0, 0, 1, 1]),
        reinits=np.zeros(5, np.int32),
        delay=np.array([2, 2, 2, 3, 3]),
        sim_step=np.array([7, 14, 21, 8, 16]),
        push_step=np.array([never, 10, 10, never, 10]),
        grasp_step=np.array([never, never, 18, never, never]),
        success_step=np.array([never, never, 20, never, never]),
    )
    nothing = episode_stats(records, 0.05)  # records without smoothness: NaN, not an error
    assert np.isnan(nothing["mean_jerk"]).all() and np.isnan(nothing["boundary_jerk"]).all()
    # The episode's running sums: its last record's are the episode's (episode 1 has no
    # boundary with two steps before it).
    records = records.replace(
        smooth=smoothness.Smoothness(
            recent=np.zeros((5, 2, 3), np.float32),
            seen=np.full(5, 2, np.int32),
            jerk_sum=np.array([1.0, 3.0, 12.0, 2.0, 4.0], np.float32),
            jerk_steps=np.array([2, 5, 8, 1, 4], np.int32),
            boundary_sum=np.array([0.0, 2.0, 6.0, 0.0, 0.0], np.float32),
            boundaries=np.array([0, 1, 2, 0, 0], np.int32),
        )
    )
    stats = episode_stats(records, 0.05)
    np.testing.assert_allclose(stats["mean_jerk"], [12 / 8, 4 / 4])
    np.testing.assert_allclose(stats["boundary_jerk"], [6 / 2, np.nan])
    np.testing.assert_array_equal(stats["success"], [True, False])
    np.testing.assert_array_equal(stats["calls"], [3, 2])
    np.testing.assert_allclose(stats["sim_s"], [1.05, 0.8])
    np.testing.assert_allclose(stats["completion_s"], [1.0, np.nan])
    np.testing.assert_allclose(stats["push_s"], [0.5, 0.5])
    np.testing.assert_allclose(stats["recovery_s"], [0.4, np.nan])
    np.testing.assert_allclose(stats["mean_delay"], [2, 3])


def test_a_latency_needs_a_latency_mode(configs, inputs):
    params, text, keys = inputs
    with pytest.raises(ValueError, match="latency_mode is 'off'"):
        jax.eval_shape(
            lambda: rollout(configs["off"], params, text, keys[0], lat=latency.fixed_steps(1))
        )
    with pytest.raises(ValueError, match="latency_mode"):
        make_loop_config("perturb", configs["off"].model, "identity", latency_mode="later")


# ---- the main job's --latency -------------------------------------------------------------------


def test_latency_flag_parses_off_measured_or_ms():
    from depthcache_jax.cli import build_parser, parse_latency

    assert parse_latency("off") is None and parse_latency("measured") == "measured"
    assert parse_latency("150") == 150.0 and parse_latency("0") == 0.0
    for bad in ("-5", "fast", "inf", "nan"):
        with pytest.raises(SystemExit, match="--latency expects"):
            parse_latency(bad)
    args = build_parser().parse_args([])
    assert args.latency == "off" and args.latency_mode == "sync"  # off by default


def test_main_job_runs_the_loop_with_a_latency(tmp_path, capsys):
    """``--latency 120`` on perturb: 3 steps a call (120 ms at 50 ms a step), said and tabled."""
    from depthcache_jax.cli import main

    args = ["--model", "tiny", "--sim-resolution", "32", "--episodes", "1", "--max-steps", "16"]
    args += ["--task", "perturb", "--compressors", "identity", "--latency", "120"]
    code = main([*args, "--out", str(tmp_path), "--no-progress", "--no-video"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "latency: the world keeps going for 120 ms a call (sync" in printed
    for column in ("wait steps/call", "calls/episode", "sim s/episode", "recovery s"):
        assert column in printed, column
    assert "boundary jerk m/s³" in printed
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["latency"] == 120.0 and summary["latency_mode"] == "sync"
    sim_summary = summary["compressors"]["identity"]["sim"]
    assert sim_summary["wait_steps_mean"] == 3.0
    # The episode's budget: ⌈16 / 5⌉ = 4 calls of the frozen world, 20 steps of simulated time;
    # at 3 + 5 steps a call it ends after 3 calls, at 24 steps (1.2 s).
    assert summary["compressors"]["identity"]["calls"] == 3
    assert sim_summary["episode_s"] == [1.2]
    # Every call starts its chunk after a 3-step hold: each boundary is a jump from standing still.
    (jerk,) = sim_summary["boundary_jerk"]
    assert jerk is not None and jerk > 0
