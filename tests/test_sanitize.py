"""sanitize.py: non-finite tokens replaced by the view mean, split out of groups and taken back."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax.sanitize import (
    nonfinite_tokens,
    rejoin,
    sanitize_tokens,
    sanitize_views,
    split_out,
)

P = 12


def test_replacement_is_the_mean_of_the_finite_tokens():
    tokens = jnp.array([[1.0, 2.0], [jnp.nan, 0.0], [3.0, 4.0], [jnp.inf, -jnp.inf]])
    clean, bad = sanitize_tokens(tokens)
    np.testing.assert_array_equal(bad, [False, True, False, True])
    np.testing.assert_array_equal(clean, [[1.0, 2.0], [2.0, 3.0], [3.0, 4.0], [2.0, 3.0]])
    # bfloat16 in, bfloat16 out; a view with no finite token becomes zeros.
    clean, bad = sanitize_tokens(jnp.full((3, 2), jnp.nan, jnp.bfloat16))
    assert clean.dtype == jnp.bfloat16 and bad.all() and not np.asarray(clean, np.float32).any()
    _, masks, count = sanitize_views((tokens, tokens[:2]))
    assert int(count) == 3 and [m.shape for m in masks] == [(4,), (2,)]


def _topology(draw_groups, size):
    """A valid topology: every patch points to a representative that points to itself."""
    groups = np.asarray(draw_groups[:size])
    reps = np.array([np.flatnonzero(groups == g).max() for g in groups])  # last member represents
    return reps.astype(np.int32)


def _partition(assignment):
    return sorted(tuple(np.flatnonzero(assignment == r)) for r in np.unique(assignment))


@given(
    groups=st.lists(st.integers(0, 4), min_size=P, max_size=P),
    excluded=st.lists(st.booleans(), min_size=P, max_size=P),
)
def test_split_out_then_rejoin_without_merges_is_the_identity(groups, excluded):
    assignment = _topology(groups, P)
    excluded = np.asarray(excluded)
    split, new_rep = jax.jit(split_out)(jnp.asarray(assignment), jnp.asarray(excluded))
    split = np.asarray(split)
    # A valid topology: representatives map to themselves; excluded patches are singletons with
    # nothing else assigned to them; the finite patches keep their partition.
    np.testing.assert_array_equal(split[split], split)
    for patch in np.flatnonzero(excluded):
        assert split[patch] == patch and (split == patch).sum() == 1
    finite = ~excluded
    assert _partition(np.where(finite, split, -1)[finite]) == _partition(
        np.where(finite, assignment, -1)[finite]
    )
    # A finite representative keeps its slot.
    for rep in np.unique(assignment):
        if finite[rep]:
            assert split[rep] == rep
    back = jax.jit(rejoin)(jnp.asarray(assignment), jnp.asarray(split), excluded, new_rep)
    np.testing.assert_array_equal(back, assignment)


def test_rejoin_follows_the_group_where_it_merged():
    # Groups {0, 1} (rep 1) and {2, 3} (rep 3); patch 1 (a representative) is excluded. The
    # stand-in 0 then merges into 3: patch 1 joins the merged group, whose representative is 3.
    assignment = jnp.array([1, 1, 3, 3], jnp.int32)
    excluded = jnp.array([False, True, False, False])
    split, new_rep = split_out(assignment, excluded)
    np.testing.assert_array_equal(split, [0, 1, 3, 3])
    merged = jnp.array([3, 1, 3, 3], jnp.int32)
    np.testing.assert_array_equal(rejoin(assignment, merged, excluded, new_rep), [3, 3, 3, 3])
    # Without that merge, patch 1 is the group's representative again.
    np.testing.assert_array_equal(rejoin(assignment, split, excluded, new_rep), [1, 1, 3, 3])


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_nonfinite_tokens_is_numpys_isfinite_per_row(dtype):
    """Against NumPy's elementwise test: NaN or ±inf anywhere in a row flags it; the largest
    finite values and subnormals do not."""
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(64, 16)).astype(np.float32)
    specials = [np.nan, np.inf, -np.inf, 3.0e38, -3.0e38, 1e-40]
    for row in range(0, 64, 3):
        tokens[row, rng.integers(16)] = specials[(row // 3) % len(specials)]
    x = jnp.asarray(tokens, dtype)
    want = ~np.isfinite(np.asarray(x, np.float32)).all(axis=-1)
    got = np.asarray(jax.jit(nonfinite_tokens)(x))
    np.testing.assert_array_equal(got, want)
    assert want.sum() == 12  # of rows 0, 3, ... 63 (22), those given NaN or ±inf
