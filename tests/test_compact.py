"""compact.py: gathering valid tokens into static capacities, overflow folding, buckets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax import compact, make_buckets, overflow_count, select_bucket
from depthcache_jax.matching import reduce_views


def random_reduced(seed, num=24, dim=5):
    rng = np.random.default_rng(seed)
    assignment = np.arange(num)
    for patch in range(num):
        if rng.uniform() < 0.5 and patch > 0:
            assignment[patch] = assignment[rng.integers(0, patch)]
    tokens = jnp.asarray(rng.normal(size=(num, dim)).astype(np.float32))
    return reduce_views((tokens,), (jnp.asarray(assignment),))


@given(st.integers(0, 2**31 - 1), st.integers(0, 8))
def test_compact_keeps_every_valid_token_in_raster_order(seed, extra):
    reduced = random_reduced(seed)
    count = int(reduced.num_tokens)
    tokens, mask, positions = compact(reduced, count + extra)
    valid = np.flatnonzero(np.asarray(reduced.mask))
    assert np.asarray(mask).sum() == count
    np.testing.assert_array_equal(np.asarray(positions)[:count], valid)
    np.testing.assert_array_equal(np.asarray(tokens)[:count], np.asarray(reduced.tokens)[valid])
    assert not np.asarray(mask)[count:].any()
    assert (np.asarray(tokens)[count:] == 0).all()
    # Padding repeats the last valid position (a cumsum-style rule is unaffected).
    np.testing.assert_array_equal(np.asarray(positions)[count:], valid[-1])


@given(st.integers(0, 2**31 - 1), st.integers(1, 6))
def test_overflow_folds_into_the_last_slot_without_losing_mass(seed, short):
    reduced = random_reduced(seed)
    count = int(reduced.num_tokens)
    capacity = max(1, count - short)
    tokens, mask, positions = compact(reduced, capacity)
    assert np.asarray(mask).all(), "all slots valid: nothing dropped"
    assert int(overflow_count(reduced, capacity)) == count - capacity
    sizes = np.asarray(reduced.sizes)[np.asarray(reduced.mask)]
    valid_tokens = np.asarray(reduced.tokens)[np.asarray(reduced.mask)]
    folded = (sizes[capacity - 1 :, None] * valid_tokens[capacity - 1 :]).sum(0) / sizes[
        capacity - 1 :
    ].sum()
    np.testing.assert_allclose(np.asarray(tokens)[-1], folded, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(tokens)[:-1], valid_tokens[: capacity - 1])
    # Every slot's position, the last included: the folded slot keeps its first token's position.
    valid = np.flatnonzero(np.asarray(reduced.mask))
    np.testing.assert_array_equal(np.asarray(positions), valid[:capacity])


def test_compact_is_jittable_with_static_capacity():
    reduced = random_reduced(0)
    got = jax.jit(compact, static_argnums=1)(reduced, 30)
    want = compact(reduced, 30)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_capacity_and_buckets():
    reduced = random_reduced(1)
    with pytest.raises(ValueError, match="capacity"):
        compact(reduced, 0)
    buckets = make_buckets(512)
    assert buckets[-1] == 512 and all(b % 8 == 0 for b in buckets)
    assert select_bucket(300, buckets) == min(b for b in buckets if b >= 300)
    assert select_bucket(512, buckets) == 512
    with pytest.raises(ValueError, match="largest bucket"):
        select_bucket(513, buckets)


def test_bad_bucket_arguments_say_what_is_wrong():
    with pytest.raises(ValueError, match="select_bucket: buckets must be ints >= 1"):
        select_bucket(10, [])
    with pytest.raises(ValueError, match="select_bucket: buckets"):
        select_bucket(10, [16.0, 32])
    with pytest.raises(ValueError, match="exceed the largest bucket 32"):
        select_bucket(40, [16, 32])
    with pytest.raises(ValueError, match="make_buckets: total"):
        make_buckets(0)
    with pytest.raises(ValueError, match="make_buckets: sizes"):
        make_buckets(512, (0.5, 1.5))
