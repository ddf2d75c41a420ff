"""The one compact → model → attention path (`model_call`), against NumPy, and its three callers.

The slot maps and the compacted sizes are checked against loops written out in NumPy. The model
call's argument handling is checked with a recording `models.sample_actions`. Then the closed loop
(`rollout.act`), the deployment loop (`deploy.act_compact`) and the server (`serve.session._act_one`,
alone and batched) are run on the same `Reduced`, text and key with the real tiny model: they must
give the same actions, because they are one path.
"""

import functools

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from depthcache_jax import compressors, deploy, init, models, rollout, step  # noqa: E402
from depthcache_jax.compact import compact, compact_sizes  # noqa: E402
from depthcache_jax.model_call import (  # noqa: E402
    CallSpec,
    call_model,
    compact_call,
    slot_attention,
    slot_mask,
)
from depthcache_jax.models.config import tiny_config  # noqa: E402
from depthcache_jax.rollout import instruction_tokens, loop_views, make_loop_config  # noqa: E402
from depthcache_jax.serve import session as served  # noqa: E402
from depthcache_jax.synthetic import make_episode  # noqa: E402
from depthcache_jax.types import Reduced  # noqa: E402

RESOLUTION = 32


def _random_reduced(rng, n=24, d=4, keep=0.5):
    mask = rng.random(n) < keep
    mask[rng.integers(n)] = True
    return Reduced(
        tokens=jnp.asarray(rng.normal(size=(n, d)), jnp.float32),
        mask=jnp.asarray(mask),
        positions=jnp.arange(n, dtype=jnp.int32),
        sizes=jnp.asarray(np.where(mask, rng.integers(1, 5, n), 0), jnp.int32),
        num_tokens=jnp.int32(mask.sum()),
        assignment=jnp.arange(n, dtype=jnp.int32),
        num_nonfinite=jnp.int32(0),
    )


def _sizes_reference(mask, sizes, capacity):
    out = np.zeros(capacity, np.int64)
    rank = 0
    for valid, size in zip(mask, sizes, strict=True):
        if valid:
            out[min(rank, capacity - 1)] += size  # overflow folds into the last slot
            rank += 1
    return out


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("capacity", [4, 16, 32])
def test_compact_sizes_follow_the_gather_order_and_fold_the_overflow(seed, capacity):
    rng = np.random.default_rng(seed)
    reduced = _random_reduced(rng)
    got = np.asarray(compact_sizes(reduced, capacity))
    want = _sizes_reference(np.asarray(reduced.mask), np.asarray(reduced.sizes), capacity)
    np.testing.assert_array_equal(got, want)
    # Every patch stays represented: the sizes sum to the valid tokens' sizes.
    assert got.sum() == int(np.asarray(reduced.sizes).sum())
    # The slots `compact` marks valid are the ones with a size.
    _, mask, _ = compact(reduced, capacity)
    np.testing.assert_array_equal(np.asarray(mask), got > 0)


@pytest.mark.parametrize("seed", range(4))
def test_attention_and_kept_slots_follow_the_positions(seed):
    rng = np.random.default_rng(seed)
    c, n = 10, 16
    positions = rng.choice(n, c, replace=False)
    mask = rng.random(c) < 0.7
    attention = rng.random(c).astype(np.float32)
    want_attention = np.zeros(n, np.float32)
    want_kept = np.zeros(n, bool)
    for i in range(c):
        if mask[i]:
            want_attention[positions[i]] += attention[i]
            want_kept[positions[i]] = True
    got = slot_attention(jnp.asarray(attention), jnp.asarray(mask), jnp.asarray(positions), n)
    np.testing.assert_allclose(np.asarray(got), want_attention, rtol=1e-6)
    got_kept = slot_mask(jnp.asarray(mask), jnp.asarray(positions), n)
    np.testing.assert_array_equal(np.asarray(got_kept), want_kept)


def test_call_spec_rejects_a_bad_position_rule():
    with pytest.raises(ValueError, match="positions: 'patch' or 'cumsum', got 'raster'"):
        CallSpec(tiny_config(), 16, positions="raster")


@pytest.mark.parametrize("positions", ["patch", "cumsum"])
@pytest.mark.parametrize("proportional", [False, True])
def test_call_model_passes_what_the_spec_says(monkeypatch, positions, proportional):
    model = tiny_config()
    seen = {}

    def sample_actions(config, params, tokens, mask, image_positions, text_tokens, text_mask, key,
                       image_sizes=None, prune=None):  # fmt: skip
        seen.update(positions=image_positions, sizes=image_sizes, prune=prune, tokens=tokens)
        horizon, dims = config.action_horizon, config.action_dim
        attention = jnp.arange(tokens.shape[1], dtype=jnp.float32)[None]
        return jnp.ones((1, horizon, dims), jnp.bfloat16), attention, mask

    monkeypatch.setattr(models, "sample_actions", sample_actions)
    spec = CallSpec(model, 8, None, positions, proportional)
    tokens = jnp.ones((6, model.width), jnp.bfloat16)
    mask = jnp.array([True, True, False, True, False, False])
    pos = jnp.array([7, 2, 0, 5, 0, 0], jnp.int32)
    sizes = jnp.array([1, 3, 0, 2, 0, 0], jnp.int32)
    text = (jnp.zeros((4,), jnp.int32), jnp.ones((4,), bool))
    actions, attention, kept, used = call_model(
        spec, None, text, tokens, mask, pos, sizes, jax.random.key(0)
    )
    assert seen["tokens"].shape == (1, 6, model.width) and seen["tokens"].dtype == jnp.float32
    assert (seen["positions"] is None) == (positions == "cumsum")
    assert (seen["sizes"] is None) == (not proportional)
    assert seen["prune"] is None
    assert actions.dtype == jnp.float32 and actions.shape == (model.action_horizon, 32)
    np.testing.assert_array_equal(np.asarray(attention), [0, 0, 1, 0, 0, 3, 0, 0])
    np.testing.assert_array_equal(np.asarray(kept), [0, 0, 1, 0, 0, 1, 0, 1])
    assert int(used) == 3


def test_compact_call_gives_the_model_the_compacted_sizes(monkeypatch):
    """Under proportional attention the model's log(size) bias reads the compacted sizes."""
    seen = {}

    def sample_actions(config, params, tokens, mask, image_positions, text_tokens, text_mask, key,
                       image_sizes=None, prune=None):  # fmt: skip
        seen.update(sizes=image_sizes, positions=image_positions, mask=mask)
        horizon, dims = config.action_horizon, config.action_dim
        return jnp.zeros((1, horizon, dims)), jnp.zeros(mask.shape), mask

    monkeypatch.setattr(models, "sample_actions", sample_actions)
    rng = np.random.default_rng(3)
    reduced = _random_reduced(rng, d=tiny_config().width)
    capacity = 16
    spec = CallSpec(tiny_config(), 24, None, "patch", True)
    text = (jnp.zeros((4,), jnp.int32), jnp.ones((4,), bool))
    compact_call(spec, None, text, reduced, capacity, jax.random.key(0))
    mask, sizes = np.asarray(reduced.mask), np.asarray(reduced.sizes)
    want = _sizes_reference(mask, sizes, capacity)
    np.testing.assert_array_equal(np.asarray(seen["sizes"])[0], want)
    valid = np.flatnonzero(mask)[:capacity]
    np.testing.assert_array_equal(np.asarray(seen["positions"])[0][: len(valid)], valid)


def test_call_model_prunes_at_the_capacity_of_the_call():
    views = loop_views(tiny_config(), RESOLUTION)
    fastv = compressors.get("fastv", views=views)
    spec = CallSpec(tiny_config(), fastv.config.num_image_tokens, fastv.config)
    for capacity in (8, 16, 32):
        assert spec.model_prune(capacity) == fastv.config.model_prune(capacity)
    assert CallSpec(tiny_config(), 32).model_prune(16) is None


# ---- the three callers on the same inputs, with the real tiny model ------------------------------


def _model():
    return tiny_config("float32").replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))


@functools.cache
def _setup():
    model = _model()
    compressor = compressors.get(
        "depthcache", views=loop_views(model, RESOLUTION), warmup_frames=1, merge_window=1
    )
    cfg = make_loop_config(
        "pick_place", model, compressor, num_calls=4, resolution=RESOLUTION, episode_calls=2
    )
    params = models.init_params(model, jax.random.key(0))
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    leaves = [x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
    params = jax.tree.unflatten(tree, leaves)
    frames = make_episode(compressor.config, jax.random.key(2), 4)
    state = init(compressor.config)
    for t in range(4):
        reduced, state = jax.jit(step, static_argnums=0)(
            compressor.config, state, jax.tree.map(lambda x, t=t: x[t], frames)
        )
    return cfg, params, instruction_tokens(cfg), reduced


def test_loop_deployment_and_server_take_one_path_to_the_same_actions():
    cfg, params, text, reduced = _setup()
    count = int(reduced.num_tokens)
    assert count < cfg.num_tokens, "the test needs a compressed frame"
    capacity = -(-count // 8) * 8
    seed, episode, call = 3, 1, 2
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), episode), call)
    want = compact_call(rollout.call_spec(cfg), params, text, reduced, capacity, key)

    looped = rollout.act(cfg, params, text, *compact(reduced, capacity),
                         compact_sizes(reduced, capacity), key)  # fmt: skip
    deployed = deploy.act_compact(cfg, params, text, reduced, capacity, key)
    spec = served._ActSpec(rollout.call_spec(cfg), capacity)
    args = (spec, params, reduced, *text, np.uint32(seed), np.int32(episode), np.int32(call))
    alone = served._act_one(*args)

    for got in (looped, deployed):
        np.testing.assert_allclose(got[0], want[0][:, : got[0].shape[1]], atol=2e-5)
        np.testing.assert_allclose(got[1], want[1], atol=2e-5)
        assert int(got[3]) == int(want[3])
    np.testing.assert_allclose(alone[0], want[0], atol=2e-5)
    np.testing.assert_allclose(alone[1], want[1], atol=2e-5)
    assert int(alone[2]) == int(want[3]) == count


def test_the_batched_server_call_equals_one_call_per_robot():
    cfg, params, text, reduced = _setup()
    capacity = cfg.num_tokens
    spec = served._ActSpec(rollout.call_spec(cfg), capacity)
    batch = jax.tree.map(lambda leaf: jnp.stack([leaf, leaf, leaf]), reduced)
    rows = np.array([2, 0, 1], np.int32)
    episodes, calls = np.array([0, 1, 4], np.int32), np.array([5, 0, 2], np.int32)
    stacked = tuple(np.stack([np.asarray(t)] * 3) for t in text)
    actions, attention, used = served._act_batch(
        spec, params, batch, rows, *stacked, np.uint32(9), episodes, calls
    )
    for j in range(3):
        one = served._act_one(spec, params, reduced, *text, np.uint32(9), episodes[j], calls[j])
        np.testing.assert_allclose(actions[j], one[0], atol=2e-5)
        np.testing.assert_allclose(attention[j], one[1], atol=2e-5)
        assert int(used[j]) == int(one[2])
    assert not np.allclose(actions[0], actions[1]), "each robot's call has its own noise"
