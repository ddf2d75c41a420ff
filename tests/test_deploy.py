"""The bucketed deployment loop: compacted model calls equal the masked path; no token dropped."""

import functools
import types

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from depthcache_jax import (  # noqa: E402  # noqa: E402
    compact,
    compressors,
    deploy,
    init,
    make_buckets,
    models,
    overflow_count,
    rollout,
    select_bucket,
    step,
)
from depthcache_jax.models.config import tiny_config  # noqa: E402
from depthcache_jax.rollout import instruction_tokens, loop_views, make_loop_config  # noqa: E402
from depthcache_jax.synthetic import make_episode  # noqa: E402

RESOLUTION = 32


def _model(dtype="float32"):
    return tiny_config(dtype).replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))


def _config(model, name="depthcache", **overrides):
    views = loop_views(model, RESOLUTION)
    compressor = compressors.get(name, views=views, **overrides)
    return make_loop_config(
        "pick_place", model, compressor, num_calls=4, resolution=RESOLUTION, episode_calls=2
    )


def _perturbed_params(model):
    # Adaptive-norm gates start at zero (openpi), which makes the action expert ignore the prefix;
    # perturb every leaf so the comparison sees the image tokens.
    params = models.init_params(model, jax.random.key(0))
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    leaves = [x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
    return jax.tree.unflatten(tree, leaves)


@functools.lru_cache
def _reduced_after(core, steps):
    """A DepthCache `Reduced` with merged tokens (synthetic frames of the loop's layout)."""
    frames = make_episode(core, jax.random.key(2), steps)
    state = init(core)
    compress = jax.jit(step, static_argnums=0)
    for t in range(steps):
        reduced, state = compress(core, state, jax.tree.map(lambda x, t=t: x[t], frames))
    return reduced


@pytest.mark.parametrize("dtype,tol", [("float32", 2e-5), ("bfloat16", 3e-2)])
def test_compacted_actions_equal_the_masked_path(dtype, tol):
    model = _model(dtype)
    cfg = _config(model, warmup_frames=1, merge_window=1)
    params = _perturbed_params(model)
    text = instruction_tokens(cfg)
    reduced = _reduced_after(cfg.compressor.config, 4)
    count = int(reduced.num_tokens)
    assert count < cfg.num_tokens, "the test needs a compressed frame"
    key = jax.random.key(7)
    chunk, attention, kept, used = deploy.act_masked(cfg, params, text, reduced, key)
    buckets = make_buckets(cfg.num_tokens)
    for capacity in sorted({select_bucket(count, buckets), count}):
        got = deploy.act_compact(cfg, params, text, reduced, capacity, key)
        np.testing.assert_allclose(got[0], chunk, atol=tol, rtol=tol)
        np.testing.assert_allclose(got[1], attention, atol=tol, rtol=tol)
        np.testing.assert_array_equal(got[2], kept)
        assert int(got[3]) == int(used) == count
    assert float(np.abs(chunk).max()) > 0


def test_bucket_choice_never_drops_a_valid_token():
    model = _model()
    cfg = _config(model, warmup_frames=1, merge_window=1)
    core = cfg.compressor.config
    frames = make_episode(core, jax.random.key(3), 12)
    buckets = make_buckets(cfg.num_tokens)
    state = init(core)
    compress = jax.jit(step, static_argnums=0)
    for t in range(12):
        reduced, state = compress(core, state, jax.tree.map(lambda x, t=t: x[t], frames))
        count = int(reduced.num_tokens)
        capacity = select_bucket(count, buckets)
        assert capacity >= count and int(overflow_count(reduced, capacity)) == 0
        _, mask, positions = compact(reduced, capacity)
        assert int(mask.sum()) == count
        np.testing.assert_array_equal(
            np.asarray(positions)[:count], np.nonzero(np.asarray(reduced.mask))[0]
        )


@pytest.mark.slow
def test_deployment_loop_compiles_once_per_bucket_and_reports():
    model = _model()
    cfg = _config(model, warmup_frames=1, merge_window=1)
    params = models.init_params(model, jax.random.key(0))
    text = instruction_tokens(cfg)
    records, stats = deploy.run_deployment(cfg, params, text, jax.random.key(0), num_calls=5)
    summary = stats.summary()
    assert summary["calls"] == 5
    assert stats.nonfinite == [0] * 5 and summary["nonfinite_tokens"] == 0
    for count, bucket, record in zip(stats.counts, stats.buckets, records):
        assert bucket >= count and int(record.num_tokens) == count
        assert int(np.asarray(record.kept).sum()) == count
    # Two episodes of two calls (auto-reset) and one more: each piece compiled once, the model
    # once per bucket used.
    assert [int(r.episode) for r in records] == [0, 0, 1, 1, 2]
    assert summary["model_compiles"] == len(summary["buckets_used"])
    for piece in ("observe", "compress", "execute", "advance"):
        assert stats.traces.get(piece, 0) <= 1, stats.traces
    # XLA compiled only in the first call and where a bucket was first used (a trace count alone
    # would miss a re-lowering).
    for index in summary["calls_that_compiled"]:
        assert index == 0 or stats.buckets[index] not in stats.buckets[:index], stats.compiles
    # The reported numbers, recomputed from the records: each call's bucket is the smallest
    # default bucket holding its count; the waste is Σ(bucket − count) / Σ bucket.
    counts = [int(r.num_tokens) for r in records]
    buckets = [select_bucket(c, make_buckets(cfg.num_tokens)) for c in counts]
    assert stats.counts == counts and stats.buckets == buckets
    assert summary["buckets_used"] == sorted(set(buckets))
    assert summary["tokens_mean"] == pytest.approx(np.mean(counts))
    waste = sum(b - c for b, c in zip(buckets, counts)) / sum(buckets)
    assert summary["padding_waste"] == pytest.approx(waste)
    assert summary["read_count_ms_median"] == pytest.approx(np.median(stats.read_ms[1:]))
    # A second run (new seed) compiles nothing.
    _, again = deploy.run_deployment(cfg, params, text, jax.random.key(1), num_calls=2)
    assert again.summary()["calls_that_compiled"] in ([], [0]), again.compiles
    assert all(
        k.startswith("act_compact") and k.split("/")[1] not in map(str, summary["buckets_used"])
        for k in again.traces
    ), again.traces
    # until_episodes counts every ended episode: two episodes of two calls end after call 4.
    ended, _ = deploy.run_deployment(
        cfg, params, text, jax.random.key(1), num_calls=10, until_episodes=2
    )
    assert [int(r.episode) for r in ended] == [0, 0, 1, 1]
    assert [bool(r.done) for r in ended] == [False, True, False, True]


def test_the_noise_key_is_the_rollouts_formula():
    """`deploy` and `rollout` draw call ``c``'s noise from ``fold_in(fold_in(key, 2**20), c)``."""
    assert deploy.sampling_key is rollout.sampling_key
    loop = types.SimpleNamespace(key=jax.random.key(11), total_calls=jax.numpy.int32(5))
    want = jax.random.fold_in(jax.random.fold_in(jax.random.key(11), 1 << 20), 5)
    got = deploy.sampling_key(loop)
    np.testing.assert_array_equal(jax.random.key_data(got), jax.random.key_data(want))
    other = deploy.sampling_key(types.SimpleNamespace(key=loop.key, total_calls=6))
    assert not np.array_equal(jax.random.key_data(other), jax.random.key_data(want))
