"""matching.py: region-restricted bipartite soft matching vs a NumPy ToMe reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax.matching import (
    _first_max,
    bipartite_round,
    group_tokens,
    merge_rounds,
    reduce_views,
)


def _reference_round(group, is_token, region, num_merges):
    """ToMe's bipartite soft matching, per region, written plainly."""
    num = len(group)
    destination = np.arange(num)
    merged = np.zeros(len(num_merges), int)
    unit = group / np.maximum(np.linalg.norm(group, axis=1, keepdims=True), 1e-6)
    for k in range(len(num_merges)):
        members = [i for i in range(num) if is_token[i] and region[i] == k]
        sources, dests = members[0::2], members[1::2]
        if not dests:
            continue
        edges = []
        for s in sources:
            scores = [unit[s] @ unit[d] for d in dests]
            edges.append((max(scores), s, dests[int(np.argmax(scores))]))
        edges.sort(key=lambda e: -e[0])
        for _, s, d in edges[: max(num_merges[k], 0)]:
            destination[s] = d
            merged[k] += 1
    return destination, merged


@given(st.integers(0, 2**31 - 1), st.integers(0, 12))
def test_round_matches_reference(seed, wanted):
    rng = np.random.default_rng(seed)
    num = 24
    group = rng.normal(size=(num, 6)).astype(np.float32)
    is_token = rng.uniform(size=num) < 0.8
    region = rng.integers(-1, 3, size=num)
    num_merges = np.array([wanted, wanted // 2, 3])
    got_dest, got_merged = bipartite_round(
        jnp.asarray(group), jnp.asarray(is_token), jnp.asarray(region), jnp.asarray(num_merges)
    )
    want_dest, want_merged = _reference_round(group, is_token, region, num_merges)
    np.testing.assert_array_equal(np.asarray(got_merged), want_merged)
    np.testing.assert_array_equal(np.asarray(got_dest), want_dest)


def test_merges_stay_inside_regions_and_excluded_never_merge():
    rng = np.random.default_rng(0)
    tokens = jnp.asarray(rng.normal(size=(32, 4)).astype(np.float32))
    region = jnp.asarray(np.r_[np.full(4, -1), np.repeat([0, 1], 14)])
    assignment, merged = merge_rounds(
        tokens, jnp.arange(32), region, jnp.asarray([10, 10]), rounds=2
    )
    assignment = np.asarray(assignment)
    assert np.asarray(merged).tolist() == [10, 10]
    np.testing.assert_array_equal(assignment[:4], np.arange(4))
    assert not np.isin(np.arange(4), assignment[4:]).any(), "nothing merges into excluded"
    region_np = np.asarray(region)
    assert (region_np[assignment] == region_np).all(), "every patch stays in its region"
    assert (assignment[assignment] == assignment).all(), "representatives map to themselves"


def test_one_round_removes_at_most_half():
    tokens = jnp.asarray(np.random.default_rng(1).normal(size=(10, 4)).astype(np.float32))
    _, merged = merge_rounds(tokens, jnp.arange(10), jnp.zeros(10, int), jnp.asarray([9]), 1)
    assert int(merged[0]) == 5
    _, merged = merge_rounds(tokens, jnp.arange(10), jnp.zeros(10, int), jnp.asarray([9]), 3)
    assert int(merged[0]) == 5 + 3 + 1, "ceil(n/2) sources per round: 10 -> 5 -> 2 -> 1"


def test_group_tokens_are_size_weighted_means():
    tokens = jnp.asarray(np.arange(12, dtype=np.float32).reshape(6, 2))
    assignment = jnp.asarray([1, 1, 2, 3, 3, 3])
    means, sizes = group_tokens(tokens, assignment)
    assert np.asarray(sizes).tolist() == [0, 2, 1, 3, 0, 0]
    np.testing.assert_allclose(np.asarray(means)[1], np.asarray(tokens)[:2].mean(0))
    np.testing.assert_allclose(np.asarray(means)[3], np.asarray(tokens)[3:].mean(0))


def test_reduce_views_offsets_and_dtype():
    first = jnp.ones((4, 3), jnp.bfloat16)
    second = jnp.full((2, 3), 2.0, jnp.bfloat16)
    reduced = reduce_views((first, second), (jnp.asarray([1, 1, 2, 3]), jnp.asarray([0, 0])))
    assert reduced.tokens.dtype == jnp.bfloat16
    assert np.asarray(reduced.mask).tolist() == [False, True, True, True, True, False]
    # Invalid slots hold zero tokens and size 0; positions are the slot indices.
    assert (np.asarray(reduced.tokens, np.float32)[[0, 5]] == 0).all()
    assert np.asarray(reduced.sizes).tolist() == [0, 2, 1, 1, 2, 0]
    assert np.asarray(reduced.positions).tolist() == list(range(6))
    assert reduced.positions.dtype == jnp.int32
    assert np.asarray(reduced.assignment).tolist() == [1, 1, 2, 3, 4, 4]
    assert int(reduced.num_tokens) == 4


@given(st.integers(0, 2**31 - 1), st.integers(1, 9), st.integers(1, 9))
def test_first_max_is_argmax_with_ties_nans_and_signed_zeros(seed, rows, cols):
    """`_first_max` (the vectorised argmax `bipartite_round` uses) is `jnp.argmax`, bit for bit."""
    rng = np.random.default_rng(seed)
    values = np.array([-1.0, 0.0, -0.0, 0.5, 1.0, -np.inf, np.nan], np.float32)
    scores = jnp.asarray(
        rng.choice(values, size=(rows, cols), p=[0.2, 0.15, 0.15, 0.2, 0.15, 0.1, 0.05])
    )
    got = _first_max(scores, scores.max(axis=1))
    np.testing.assert_array_equal(got, jnp.argmax(scores, axis=1))


def test_merge_rounds_with_nothing_wanted_returns_its_input():
    """A round with no merge wanted is skipped; the topology and the counts come back as given."""
    rng = np.random.default_rng(3)
    tokens = jnp.asarray(rng.normal(size=(16, 4)).astype(np.float32))
    assignment = jnp.asarray([0, 0, 2, 2, 4, 5, 6, 6, 8, 9, 10, 11, 12, 13, 14, 15], jnp.int32)
    region = jnp.asarray(rng.integers(-1, 2, size=16), jnp.int32)
    for wanted in ([0, 0], [-1, 0]):
        got, made = merge_rounds(tokens, assignment, region, jnp.asarray(wanted, jnp.int32), 2)
        np.testing.assert_array_equal(got, assignment)
        np.testing.assert_array_equal(made, [0, 0])


def test_first_max_on_wide_rows_where_the_vectorised_max_drops_nans():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(6, 2048)).astype(np.float32)
    scores[1, 5] = np.nan
    scores[2, 2047] = np.nan
    scores[3, 0] = np.inf
    scores[4, 100:110] = scores[4].max() + 1  # ties: the first wins
    scores[5] = -np.inf
    scores = jnp.asarray(scores)
    got = _first_max(scores, scores.max(axis=1))
    np.testing.assert_array_equal(got, jnp.argmax(scores, axis=1))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("how", ["static", "traced"])
def test_reduce_views_identity_path_is_the_scatter_bit_for_bit(dtype, how):
    """A view declared identity (statically or by a traced predicate under ``jit``) gives the
    scatter's `Reduced`, bit for bit, -0.0 (0.0 + -0.0 = +0.0 in the scatter) and NaN included;
    the values against a NumPy reference: tokens with -0.0 as +0.0, sizes 1."""
    rng = np.random.default_rng(1)
    wrist = rng.normal(size=(6, 3)).astype(np.float32)
    wrist[0, 0], wrist[2, 1], wrist[4, 2] = -0.0, np.nan, 0.0
    views = (jnp.asarray(rng.normal(size=(4, 3)), dtype), jnp.asarray(wrist, dtype))
    assignments = (jnp.asarray([1, 1, 2, 3]), jnp.arange(6))
    want = reduce_views(views, assignments)

    def bits(reduced):
        return [np.atleast_1d(np.asarray(x)).view(np.uint8) for x in jax.tree.leaves(reduced)]

    if how == "static":
        got = reduce_views(views, assignments, identity=(False, True))
    else:
        fn = jax.jit(lambda v, a, same: reduce_views(v, a, identity=(False, same)))
        got = fn(views, assignments, jnp.asarray(True))
        scattered = fn(views, assignments, jnp.asarray(False))
        for g, w in zip(bits(scattered), bits(want), strict=True):
            np.testing.assert_array_equal(g, w)
    for g, w in zip(bits(got), bits(want), strict=True):
        np.testing.assert_array_equal(g, w)
    reference = np.where(wrist == 0.0, np.float32(0.0), wrist).astype(np.asarray(views[1]).dtype)
    out = np.asarray(got.tokens)[4:]
    np.testing.assert_array_equal(out.view(np.uint8), reference.view(np.uint8))
    assert not np.signbit(out[0, 0]) and np.asarray(got.sizes)[4:].tolist() == [1] * 6
