"""sanitize.py on small hand-made inputs: the replacement is the mean over the *finite* tokens."""

import jax.numpy as jnp
import numpy as np

from depthcache_jax.sanitize import sanitize_tokens, sanitize_views


def test_the_fill_divides_by_the_finite_count_not_the_bad_one():
    tokens = jnp.array([[1.0, 2.0], [3.0, 4.0], [5.0, 9.0], [jnp.nan, 1.0]])
    clean, bad = sanitize_tokens(tokens)
    np.testing.assert_array_equal(bad, [False, False, False, True])
    np.testing.assert_array_equal(clean[3], [3.0, 5.0])  # (1 + 3 + 5) / 3, (2 + 4 + 9) / 3
    np.testing.assert_array_equal(clean[:3], tokens[:3])  # finite tokens pass bit-exactly


def test_views_are_sanitised_apart_and_counted_together():
    first = jnp.array([[1.0], [jnp.inf], [3.0]])
    second = jnp.array([[-jnp.inf], [10.0], [jnp.nan], [20.0], [30.0]])
    (clean_first, clean_second), (bad_first, bad_second), count = sanitize_views((first, second))
    np.testing.assert_array_equal(clean_first[:, 0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(clean_second[:, 0], [20.0, 10.0, 20.0, 20.0, 30.0])
    np.testing.assert_array_equal(bad_first, [False, True, False])
    np.testing.assert_array_equal(bad_second, [True, False, True, False, False])
    assert int(count) == 3 and count.dtype == jnp.int32
