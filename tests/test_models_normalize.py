"""Quantile normalisation and openpi's norm_stats.json."""

import json

import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from depthcache_jax import models
from depthcache_jax.models.normalize import save_norm_stats

STATS = models.NormStats(
    mean=np.zeros(3, np.float32),
    std=np.ones(3, np.float32),
    q01=np.array([-2.0, 0.0, 1.0], np.float32),
    q99=np.array([2.0, 1.0, 3.0], np.float32),
)


def test_quantiles_map_to_unit_interval_and_padding_passes_through():
    x = np.stack([STATS.q01, STATS.q99])
    np.testing.assert_allclose(models.normalize(x, STATS), [[-1, -1, -1], [1, 1, 1]], atol=1e-5)
    padded = models.pad_to_dim(np.array([[0.0, 0.5, 2.0]], np.float32), 5)
    out = models.normalize(padded, STATS)
    assert out.shape == (1, 5)
    np.testing.assert_allclose(out[0, :3], [0.0, 0.0, 0.0], atol=1e-5)
    np.testing.assert_array_equal(out[0, 3:], 0.0)
    jax_out = models.normalize(jnp.asarray(padded), STATS)
    np.testing.assert_allclose(jax_out, out, atol=1e-6)


@given(arrays(np.float32, (4, 3), elements=st.floats(-10, 10, width=32)))
def test_unnormalize_inverts_normalize(x):
    np.testing.assert_allclose(
        models.unnormalize(models.normalize(x, STATS), STATS), x, rtol=1e-5, atol=1e-4
    )


def test_norm_stats_json_round_trip(tmp_path):
    path = tmp_path / "norm_stats.json"
    save_norm_stats(path, {"state": STATS, "actions": STATS})
    assert set(json.loads(path.read_text())["norm_stats"]) == {"state", "actions"}
    loaded = models.load_norm_stats(tmp_path)
    np.testing.assert_array_equal(loaded["actions"].q99, STATS.q99)
