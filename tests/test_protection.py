"""protection.py: P_att (μ + σ), P_edge and their union against the NumPy reference."""

import core_reference as ref
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax.protection import attention_protection, protection_set

_protection_set = jax.jit(protection_set, static_argnames=("num_std", "edge_threshold", "enabled"))


def test_uniform_random_attention_protects_above_mean_plus_std():
    """Non-one-hot attention, where μ and μ + σ protect different sets (3 vs 10 patches here)."""
    attention = np.random.default_rng(0).uniform(size=16).astype(np.float32)
    got = np.asarray(attention_protection(jnp.asarray(attention), 1.0))
    want = attention > attention.astype(np.float64).mean() + attention.astype(np.float64).std()
    np.testing.assert_array_equal(got, want)
    assert got.sum() == 3 and (attention > attention.mean()).sum() == 10


@given(
    st.integers(0, 2**31 - 1),
    st.sampled_from([0.5, 1.0, 2.0]),
    st.sampled_from(["uniform", "exponential", "blob"]),
    st.booleans(),
)
def test_protection_set_matches_reference(seed, num_std, kind, enabled):
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        attention = rng.uniform(size=256)
    elif kind == "exponential":
        attention = rng.exponential(size=256)
    else:
        y, x = np.mgrid[0:16, 0:16]
        cy, cx = rng.uniform(0, 16, size=2)
        attention = np.exp(-((y - cy) ** 2 + (x - cx) ** 2).ravel() / 4.0) + 0.05 * rng.uniform(
            size=256
        )
    attention = attention.astype(np.float32)
    edge = rng.exponential(0.05, size=256).astype(np.float32)
    known = rng.uniform(size=256) < 0.9
    protected, attended = _protection_set(
        jnp.asarray(attention),
        jnp.asarray(edge),
        jnp.asarray(known),
        num_std=num_std,
        edge_threshold=0.05,
        enabled=enabled,
    )
    want_attended = ref.attention_protected(attention, num_std)
    want_edge = known & (edge > 0.05)
    np.testing.assert_array_equal(np.asarray(attended), want_attended)
    want = (want_attended | want_edge) if enabled else np.zeros(256, bool)
    np.testing.assert_array_equal(np.asarray(protected), want)


def test_constant_attention_protects_nothing():
    for value in (0.0, 0.3):
        assert not np.asarray(attention_protection(jnp.full((16,), value), 1.0)).any()


def test_edge_exactly_at_the_threshold_is_not_an_edge():
    """τ_edge is exceeded strictly; a patch of unknown depth is never an edge."""
    edge = jnp.asarray([0.04, 0.05, 0.06, 0.5], jnp.float32)
    known = jnp.asarray([True, True, True, False])
    protected, _ = protection_set(
        jnp.zeros(4), edge, known, num_std=1.0, edge_threshold=0.05, enabled=True
    )
    assert np.asarray(protected).tolist() == [False, False, True, False]
