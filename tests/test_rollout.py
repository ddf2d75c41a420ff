"""The closed loop under lax.scan and vmap: equal to Python loops, auto-reset, compiled once."""

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import dataclasses  # noqa: E402
import functools  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from models_reference import random_params  # noqa: E402

from depthcache_jax import compressors, models, sim  # noqa: E402
from depthcache_jax.models.config import tiny_config  # noqa: E402
from depthcache_jax.rollout import (  # noqa: E402
    LoopConfig,
    act,
    episode_success,
    init_loop,
    instruction_tokens,
    loop_step,
    loop_views,
    make_loop_config,
    rollout,
    task_spec,
)

RESOLUTION = 32
CALLS = 5

pytestmark = pytest.mark.slow

_TRACED: list[int] = []


@functools.partial(jax.jit, static_argnums=0)
def _jitted_step(cfg, params, text, loop):
    _TRACED.append(1)  # runs once per trace
    return loop_step(cfg, params, text, loop)


_jitted_rollout = jax.jit(rollout, static_argnums=0)


def _config(name="depthcache", **overrides) -> LoopConfig:
    model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    views = loop_views(model, RESOLUTION)
    # Warmup of one frame and one-shot merging, so a 2-call episode already compresses.
    compressor = compressors.get(name, views=views, **overrides)
    return make_loop_config(
        "pick_place", model, compressor, num_calls=CALLS, resolution=RESOLUTION, episode_calls=2
    )


@pytest.fixture(scope="module")
def setup():
    cfg = _config(warmup_frames=1, merge_window=1, use_protection=False, r_min=0.5)
    params = models.init_params(cfg.model, jax.random.key(0))
    text = instruction_tokens(cfg)
    return cfg, params, text


_batched_rollout = jax.jit(jax.vmap(rollout, in_axes=(None, None, None, 0)), static_argnums=0)
#: The environments of the module's one batched rollout (one compile serves every test).
SEEDS = (1, 2)


@pytest.fixture(scope="module")
def batched(setup):
    cfg, params, text = setup
    keys = jnp.stack([jax.random.key(seed) for seed in SEEDS])
    return jax.device_get(_batched_rollout(cfg, params, text, keys))


@pytest.fixture(scope="module")
def scanned(batched):
    """Environment 0 (seed 1) of the batched rollout."""
    return jax.tree.map(lambda x: x[0], batched)


def _python_loop(cfg, params, text, seed):
    loop = init_loop(cfg, jax.random.key(seed))
    states, records = [loop], []
    for _ in range(CALLS):
        loop, record = _jitted_step(cfg, params, text, loop)
        states.append(loop)
        records.append(record)
    return jax.device_get(states), jax.device_get(records)


@pytest.fixture(scope="module")
def looped(setup):
    return _python_loop(*setup, SEEDS[0])


def _assert_records_close(a, b):
    for name in ("num_tokens", "kept", "done", "episode", "success", "carrying", "reinits"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_allclose(a.actions, b.actions, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(a.gripper, b.gripper, atol=1e-5)


def test_scan_equals_python_loop(scanned, looped):
    _, records = scanned
    _, loop_records = looped
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *loop_records)
    _assert_records_close(records, stacked)
    np.testing.assert_array_equal(records.episode, [0, 0, 1, 1, 2])
    # Compression happened inside each episode, and the count went back to N after a reset.
    counts = np.asarray(records.num_tokens)
    assert counts[0] == 32 and counts[1] < 32 and counts[2] == 32 and counts[3] < 32
    assert episode_success(records).shape == (3,)
    # The record carries DepthCache's own re-init counter of the episode (before any auto-reset).
    states, _ = looped
    for call in np.nonzero(~np.asarray(records.done))[0]:
        assert records.reinits[call] == states[call + 1].compressor.reinit_count
    assert records.reinits.dtype == np.int32


def test_auto_reset_gives_a_fresh_state(setup, looped):
    cfg, _, _ = setup
    states, records = looped
    fresh_compressor = jax.device_get(cfg.compressor.init())
    for index, record in enumerate(records):
        after = states[index + 1]
        if bool(record.done):
            assert int(after.call) == 0 and int(after.episode) == int(record.episode) + 1
            assert not np.asarray(after.attention).any() and not np.asarray(after.chunk).any()
            for got, want in zip(
                jax.tree.leaves(after.compressor), jax.tree.leaves(fresh_compressor), strict=True
            ):
                np.testing.assert_array_equal(got, want)
            # A differently seeded scene: the cubes moved.
            before = np.asarray(states[index].env.data.qpos)
            assert not np.allclose(np.asarray(after.env.data.qpos)[6:], before[6:])
        else:
            assert int(after.call) == int(states[index].call) + 1


def test_no_retrace_across_episodes(setup, looped, batched):
    cfg, params, text = setup
    # `looped` made 5 calls over 3 episodes through one jitted step.
    assert len(_TRACED) == 1
    traces = models.api.TRACES["sample_actions"]
    keys = jnp.stack([jax.random.key(5), jax.random.key(6)])
    _batched_rollout(cfg, params, text, keys)  # new seeds: cached
    _jitted_step(cfg, params, text, init_loop(cfg, jax.random.key(5)))
    assert len(_TRACED) == 1 and models.api.TRACES["sample_actions"] == traces


def test_vmap_equals_loop_over_environments(setup, batched, looped):
    _, records = batched
    _, second = _python_loop(*setup, SEEDS[1])  # the step compiled for `looped`
    for index, single in enumerate([looped[1], second]):
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *single)
        _assert_records_close(jax.tree.map(lambda x, i=index: x[i], records), stacked)
    # Different seeds, different scenes.
    assert not np.allclose(records.actions[0], records.actions[1])


def test_model_kind_compressor_prunes_inside_the_model():
    # FastV: the compressor passes every token, the model keeps ⌈ρ·N⌉ after layer K, and the
    # records count what the later layers saw; the same rollout code path as DepthCache.
    cfg = _config("fastv", retention=0.5, prune_layer=1)
    cfg = dataclasses.replace(cfg, num_calls=2)
    params = models.init_params(cfg.model, jax.random.key(0))
    _, records = jax.device_get(
        _jitted_rollout(cfg, params, instruction_tokens(cfg), jax.random.key(1))
    )
    keep = cfg.compressor.config.keep_for(cfg.num_tokens)
    assert keep == 16
    np.testing.assert_array_equal(records.num_tokens, [keep, keep])
    np.testing.assert_array_equal(np.asarray(records.kept).sum(axis=1), [keep, keep])


def test_identity_is_the_uncompressed_reference_in_the_same_path():
    cfg = dataclasses.replace(_config("identity"), num_calls=2)
    params = models.init_params(cfg.model, jax.random.key(0))
    text = instruction_tokens(cfg)
    _, records = jax.device_get(_jitted_rollout(cfg, params, text, jax.random.key(1)))
    np.testing.assert_array_equal(records.num_tokens, [cfg.num_tokens] * 2)
    assert np.asarray(records.kept).all()
    np.testing.assert_array_equal(records.reinits, [0, 0])  # identity keeps no counter


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"execute": 2.5}, "execute"),
        ({"execute": 0}, "execute"),
        ({"execute": 11}, "execute"),
        ({"num_calls": 0}, "num_calls"),
        ({"episode_calls": 0}, "episode_calls"),
        ({"positions": "raster"}, "positions"),
        ({"proportional_attention": 1}, "proportional_attention"),
    ],
)
def test_loop_config_fields_are_checked_naming_the_field(changes, field):
    cfg = _config()
    with pytest.raises(ValueError, match=rf"LoopConfig\.{field}: "):
        dataclasses.replace(cfg, **changes)


def test_fastv_layer_must_exist_in_the_model():
    with pytest.raises(ValueError, match=r"prunes after layer 2; the 2-layer model"):
        _config("fastv")
    assert _config("fastv", prune_layer=1).compressor.config.prune_layer == 1


def test_the_model_gets_the_configured_position_ids(setup):
    """``positions="patch"`` sends each token's patch id, ``"cumsum"`` openpi's rule: `act` equals
    the model called directly with those ids, on a mask with gaps where the rules differ."""
    cfg, _, text = setup
    params = random_params(cfg.model, seed=2)  # nothing zero: the actions see the prefix
    rng = np.random.default_rng(3)
    num = cfg.num_tokens
    tokens = jnp.asarray(rng.normal(size=(num, cfg.model.width)).astype(np.float32))
    mask = jnp.zeros(num, bool).at[rng.choice(num, 20, replace=False)].set(True)
    patch_ids = jnp.arange(num, dtype=jnp.int32)  # a merged token keeps its patch's id
    key = jax.random.key(4)

    def direct(image_positions):
        actions, _ = models.sample_actions(
            cfg.model, params, tokens[None], mask[None], image_positions, text[0][None],
            text[1][None], key,
        )  # fmt: skip
        return np.asarray(actions[0, :, :7])

    expected = {"patch": direct(patch_ids[None]), "cumsum": direct(None)}
    assert np.abs(expected["patch"] - expected["cumsum"]).max() > 1e-3, "the rules must differ"
    for rule, want in expected.items():
        rule_cfg = dataclasses.replace(cfg, positions=rule)
        chunk, *_ = act(rule_cfg, params, text, tokens, mask, patch_ids, jnp.ones(num, int), key)
        np.testing.assert_allclose(np.asarray(chunk), want, rtol=1e-6, atol=1e-6, err_msg=rule)


def test_one_compile_runs_every_task_from_its_task_spec(setup, scanned):
    """A `TaskSpec` (with its instruction as the text) is data: one compiled (unbatched) rollout
    runs any task with its own plan and episode length, and the loop's own task through a spec
    is the default (batched) rollout's environment."""
    cfg, params, text = setup
    key = jax.random.key(1)  # the seed of `scanned`
    traced = []

    @functools.partial(jax.jit, static_argnums=0)
    def run(cfg, text, spec):
        traced.append(1)
        return rollout(cfg, params, text, key, spec)

    _, own = jax.device_get(run(cfg, text, task_spec(cfg)))
    _assert_records_close(own, scanned[1])
    stack = sim.make("stack", resolution=RESOLUTION)
    spec = task_spec(cfg, stack).replace(episode_calls=jnp.int32(3))
    final, records = jax.device_get(run(cfg, instruction_tokens(cfg, task=stack), spec))
    assert len(traced) == 1, "the spec is data: one compile serves both tasks"
    np.testing.assert_array_equal(records.episode, [0, 0, 0, 1, 1])  # 3-call episodes
    np.testing.assert_array_equal(final.env.plan_obj, stack.plan_obj)
    np.testing.assert_array_equal(final.env.plan_dest, stack.plan_dest)


def test_task_spec_rejects_a_task_the_loop_cannot_render(setup):
    cfg, _, _ = setup
    spec = task_spec(cfg, "perturb")  # by name: built like the loop's task
    assert bool(spec.perturb) and int(spec.episode_calls) == 2  # the loop's episode_calls
    with pytest.raises(ValueError, match=r"loop_task: task 'stack' has resolution=\(64, 64\)"):
        task_spec(cfg, sim.make("stack", resolution=64))
