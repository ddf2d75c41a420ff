"""`token_augment`: each sample reduced by exactly one baseline at its retention, or left whole."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from core_helpers import make_frame, small_config

from depthcache_jax.compressors.common import kept_count
from depthcache_jax.token_augment import METHODS, make_token_augment, reduce_sample, reduce_tokens

CFG = small_config()
VIEWS = CFG.views
N = CFG.num_tokens


def _tokens(seed, batch=None):
    rng = np.random.default_rng(seed)
    shape = (N, VIEWS[0].token_dim) if batch is None else (batch, N, VIEWS[0].token_dim)
    return jnp.asarray(rng.normal(size=shape).astype(np.float32))


def test_no_depthcache_stage_among_the_branches():
    augment = make_token_augment(VIEWS, 0.5)
    assert {c.name for c in augment.branches} == set(METHODS)
    assert not any("depthcache" in c.name for c in augment.branches)


def test_probability_zero_leaves_every_sample_whole():
    tokens = _tokens(0, batch=6)
    out, mask, positions = jax.jit(
        lambda t, k: reduce_tokens(make_token_augment(VIEWS, 0.0), t, k)
    )(tokens, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(out), np.asarray(tokens))
    assert np.asarray(mask).all()
    np.testing.assert_array_equal(np.asarray(positions), np.broadcast_to(np.arange(N), (6, N)))


def test_a_reduced_sample_is_exactly_one_branch_at_its_retention():
    augment = make_token_augment(VIEWS, 1.0)
    tokens = _tokens(2)
    frame = make_frame(CFG, np.random.default_rng(0)).replace(tokens=(tokens[:16], tokens[16:]))
    seen = set()
    # One compile for the draw and one per branch, not one per seed (a lambda made in the loop
    # would trace again every time).
    draw = jax.jit(lambda t, k: reduce_sample(augment, t, k))
    steps = [jax.jit(compressor.step) for compressor in augment.branches]
    for seed in range(12):
        key = jax.random.key(seed)
        out, mask, positions = draw(tokens, key)
        matches = []
        for index, compressor in enumerate(augment.branches):
            init = jax.random.key_data(jax.random.split(key, 3)[2])
            reduced, _ = steps[index](compressor.init(init), frame)
            if np.array_equal(np.asarray(reduced.mask), np.asarray(mask)) and np.allclose(
                np.asarray(reduced.tokens), np.asarray(out), atol=1e-6
            ):
                matches.append(index)
        assert matches, f"seed {seed}: the output is none of the branches"
        compressor = augment.branches[matches[0]]
        seen.add(compressor.name)
        # The kept count per view is ⌈ρ·N_v⌉ (random, ToMe) or pooling's ≥ that (whole blocks).
        kept = [int(np.asarray(mask)[i * 16 : (i + 1) * 16].sum()) for i in range(2)]
        want = kept_count(16, compressor.config.retention)
        assert all(k == want for k in kept) or compressor.name == "pool2x2", (compressor, kept)
        assert (np.asarray(positions) == np.arange(N)).all()
    assert len(seen) >= 2, "the draw reaches several methods"


def test_the_reduced_share_follows_the_probability():
    augment = make_token_augment(VIEWS, 0.5)
    _, mask, _ = jax.jit(lambda t, k: reduce_tokens(augment, t, k))(
        _tokens(3, batch=400), jax.random.key(4)
    )
    reduced = (~np.asarray(mask)).any(axis=1).mean()
    assert 0.4 < reduced < 0.6, reduced  # Binomial(400, 0.5): 5 standard deviations
