"""Exact values, on small hand-made inputs, of the bucket helpers, `compact` and the sharding
helpers (the numbers in each test are worked out by hand from the docstrings' rules)."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from depthcache_jax import compact, make_buckets, overflow_count, select_bucket, sharding
from depthcache_jax.types import Reduced

# ---- buckets --------------------------------------------------------------------------------------


def test_make_buckets_rounds_each_fraction_up_to_a_multiple_of_eight():
    assert make_buckets(512) == (256, 320, 384, 448, 512)
    # 50 → 56, 62.5 → 63 → 64, 75 → 80, 87.5 → 88, 100 (never above the total)
    assert make_buckets(100) == (56, 64, 80, 88, 100)
    assert make_buckets(10, (0.5,)) == (8, 10)  # the total is always there
    assert make_buckets(7, (0.5, 1.0)) == (7,)  # 4 → 8 is capped at 7; duplicates merge
    assert make_buckets(48, (0.1, 0.2)) == (8, 16, 48)
    assert make_buckets(1) == (1,)
    for bad in ((0.0,), (1.5,), ()):
        with pytest.raises(ValueError, match="sizes"):
            make_buckets(64, bad)
    with pytest.raises(ValueError, match="total"):
        make_buckets(0)


def test_select_bucket_is_the_smallest_that_holds_the_count():
    buckets = (80, 56, 64)  # any order
    assert [select_bucket(n, buckets) for n in (0, 1, 56, 57, 64, 65, 80)] == [
        56, 56, 56, 64, 64, 80, 80,
    ]  # fmt: skip
    with pytest.raises(ValueError, match="81 valid tokens exceed the largest bucket 80"):
        select_bucket(81, buckets)
    for bad in ((), (0, 8), (8.0,)):
        with pytest.raises(ValueError, match="buckets"):
            select_bucket(1, bad)


# ---- compact --------------------------------------------------------------------------------------

TOKENS = np.asarray([[1, 2], [9, 9], [3, 4], [5, 7], [9, 9], [0.1, -1]], np.float32)
MASK = np.asarray([True, False, True, True, False, True])
SIZES = np.asarray([1, 0, 2, 0, 0, 3], np.int32)  # slot 3: a valid token of size 0 weighs 1


def _reduced(positions=(0, 1, 2, 3, 4, 5), dtype=jnp.float32):
    tokens = jnp.asarray(np.where(MASK[:, None], TOKENS, 0.0), dtype)
    return Reduced(
        tokens=tokens,
        mask=jnp.asarray(MASK),
        positions=jnp.asarray(positions, jnp.int32),
        sizes=jnp.asarray(SIZES),
        num_tokens=jnp.int32(MASK.sum()),
        assignment=jnp.arange(6, dtype=jnp.int32),
        num_nonfinite=jnp.int32(0),
    )


def test_compact_exact_fit_gathers_the_valid_tokens_bit_for_bit():
    tokens, mask, positions = compact(_reduced(), 4)
    np.testing.assert_array_equal(tokens, TOKENS[[0, 2, 3, 5]])
    np.testing.assert_array_equal(mask, [True] * 4)
    np.testing.assert_array_equal(positions, [0, 2, 3, 5])
    assert int(overflow_count(_reduced(), 4)) == 0


def test_compact_padding_is_zero_masked_and_repeats_the_last_valid_position():
    tokens, mask, positions = compact(_reduced(positions=(10, 11, 12, 20, 21, 30)), 7)
    np.testing.assert_array_equal(mask, [True] * 4 + [False] * 3)
    np.testing.assert_array_equal(tokens[:4], TOKENS[[0, 2, 3, 5]])
    np.testing.assert_array_equal(tokens[4:], 0.0)
    np.testing.assert_array_equal(positions, [10, 12, 20, 30, 30, 30, 30])
    assert int(overflow_count(_reduced(), 7)) == 0  # room to spare is no overflow, not -3


def test_compact_overflow_merges_the_rest_into_the_last_slot_by_size():
    tokens, mask, positions = compact(_reduced(positions=(4, 5, 6, 7, 8, 9)), 2)
    merged = (2 * TOKENS[2] + 1 * TOKENS[3] + 3 * TOKENS[5]) / 6
    np.testing.assert_array_equal(tokens[0], TOKENS[0])
    np.testing.assert_allclose(tokens[1], merged, rtol=1e-6)
    np.testing.assert_array_equal(mask, [True, True])
    np.testing.assert_array_equal(positions, [4, 6])  # the last slot: its first token's
    assert int(overflow_count(_reduced(), 2)) == 2
    tokens, mask, positions = compact(_reduced(), 1)  # everything in one slot
    np.testing.assert_allclose(
        tokens[0], (TOKENS[0] + 2 * TOKENS[2] + TOKENS[3] + 3 * TOKENS[5]) / 7, rtol=1e-6
    )
    assert int(overflow_count(_reduced(), 1)) == 3


def test_compact_keeps_the_token_dtype_and_refuses_a_bad_capacity():
    tokens, _, positions = compact(_reduced(dtype=jnp.bfloat16), 5)
    assert tokens.dtype == jnp.bfloat16 and positions.dtype == jnp.int32
    np.testing.assert_array_equal(
        tokens[:4].astype(jnp.float32), TOKENS[[0, 2, 3, 5]].astype(jnp.bfloat16).astype(np.float32)
    )
    for bad in (0, 2.0):
        with pytest.raises(ValueError, match="capacity"):
            compact(_reduced(), bad)


# ---- sharding -------------------------------------------------------------------------------------


def _mesh(size):
    return types.SimpleNamespace(size=size)


def test_default_chunk_is_the_ceiling_share_of_all_devices(monkeypatch):
    monkeypatch.setattr(sharding.jax, "device_count", lambda: 4)
    assert [sharding.default_chunk(n) for n in (1, 3, 4, 5, 8, 9)] == [1, 1, 1, 2, 2, 3]
    monkeypatch.setattr(sharding.jax, "device_count", lambda: 1)
    assert sharding.default_chunk(6) == 6
    with pytest.raises(ValueError, match="at least 1"):
        sharding.default_chunk(0)


def test_padded_size_is_the_next_multiple_of_devices_times_chunk():
    assert [sharding.padded_size(n, _mesh(4), 2) for n in (1, 7, 8, 9, 16, 17)] == [
        8, 8, 8, 16, 16, 24,
    ]  # fmt: skip
    assert [sharding.padded_size(n, _mesh(4)) for n in (1, 4, 5)] == [4, 4, 8]
    assert sharding.padded_size(3, _mesh(1), 1) == 3
    with pytest.raises(ValueError, match="at least 1"):
        sharding.padded_size(0, _mesh(2))


def test_pad_batch_repeats_row_zero_and_unpad_drops_it():
    keys = jax.random.split(jax.random.key(0), 3)
    tree = {"a": np.asarray([5, 6, 7]), "b": np.arange(6.0).reshape(3, 2), "key": keys}
    padded, size = sharding.pad_batch(tree, _mesh(4), 2)
    assert size == 3
    assert np.asarray(padded["a"]).tolist() == [5, 6, 7, 5, 5, 5, 5, 5]
    np.testing.assert_array_equal(padded["b"][3:], np.broadcast_to([0.0, 1.0], (5, 2)))
    np.testing.assert_array_equal(
        jax.random.key_data(padded["key"][7]), jax.random.key_data(keys[0])
    )
    back = sharding.unpad(padded, size)
    np.testing.assert_array_equal(back["a"], tree["a"])
    np.testing.assert_array_equal(back["b"], tree["b"])
    same, _ = sharding.pad_batch({"a": np.arange(8)}, _mesh(4), 2)  # already whole: unchanged
    np.testing.assert_array_equal(same["a"], np.arange(8))
    with pytest.raises(ValueError, match=r"disagree on the batch size: \[2, 3\]"):
        sharding.pad_batch({"a": np.zeros(3), "b": np.zeros(2)}, _mesh(2))


def test_data_parallel_chunks_rows_and_replicates_the_rest():
    mesh = sharding.make_mesh(1)
    run = sharding.data_parallel(lambda w, x: w * x + jnp.sum(x), mesh, (None, 0), chunk=2)
    x = jnp.arange(8.0).reshape(4, 2)
    np.testing.assert_allclose(run(jnp.float32(3.0), x), 3 * x + x.sum(1, keepdims=True))
    with pytest.raises(ValueError, match="not a multiple of chunk 3"):
        sharding.data_parallel(lambda x: x, mesh, (0,), chunk=3)(jnp.zeros((4, 1)))
    with pytest.raises(ValueError, match="in_axes"):
        sharding.data_parallel(lambda x: x, mesh, (1,))
