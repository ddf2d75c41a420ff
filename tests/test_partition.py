"""partition.py: deterministic 1-D K-Means vs a NumPy Lloyd reference, eq. (1) ratios, targets."""

import jax.numpy as jnp
import numpy as np
from core_helpers import small_config
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax.partition import kmeans_1d, merge_ratios, merge_targets, partition
from depthcache_jax.types import PROTECTED


def _reference_kmeans(values, mask, k, iters):
    data = np.sort(values[mask])
    if len(data) == 0:
        return np.zeros(len(values), int), np.zeros(k, np.float32)
    index = np.clip(((np.arange(k) + 0.5) / k * len(data)).astype(int), 0, len(data) - 1)
    centroids = data[index].astype(np.float32)
    for _ in range(iters):
        labels = np.argmin(np.abs(values[:, None] - centroids[None]), axis=1)
        for j in range(k):
            members = mask & (labels == j)
            if members.any():
                centroids[j] = values[members].mean()
    labels = np.argmin(np.abs(values[:, None] - centroids[None]), axis=1)
    return np.where(mask, labels, 0), centroids


@given(st.integers(0, 2**31 - 1), st.integers(1, 4), st.floats(0.0, 0.9))
def test_kmeans_matches_reference(seed, k, drop):
    rng = np.random.default_rng(seed)
    values = np.concatenate(
        [rng.normal(loc, 0.05, size=20) for loc in rng.uniform(0.3, 4.0, size=3)]
    ).astype(np.float32)
    mask = rng.uniform(size=values.shape) >= drop
    labels, centroids = kmeans_1d(jnp.asarray(values), jnp.asarray(mask), k, 10)
    want_labels, want_centroids = _reference_kmeans(values, mask, k, 10)
    np.testing.assert_allclose(np.asarray(centroids), want_centroids, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(labels)[mask], want_labels[mask])
    assert np.all(np.diff(np.asarray(centroids)) >= 0), "clusters are ordered near to far"


def test_kmeans_empty_mask_is_defined():
    labels, centroids = kmeans_1d(jnp.ones(8), jnp.zeros(8, bool), 3, 5)
    assert np.asarray(centroids).tolist() == [0.0, 0.0, 0.0]
    assert np.asarray(labels).tolist() == [0] * 8


def test_merge_ratios_eq1():
    depth = jnp.asarray([1.0, 2.0, 3.0])
    ratio = merge_ratios(depth, jnp.asarray([5, 5, 5]), 0.1, 0.7)
    np.testing.assert_allclose(np.asarray(ratio), [0.1, 0.4, 0.7], rtol=1e-6)
    # d_max = d_min (constant depth): every region gets r_min, no division by zero.
    flat = merge_ratios(jnp.asarray([2.0, 2.0, 2.0]), jnp.asarray([4, 4, 4]), 0.1, 0.7)
    np.testing.assert_allclose(np.asarray(flat), [0.1, 0.1, 0.1])
    # Empty regions neither set d_min/d_max nor divide by zero.
    sparse = merge_ratios(jnp.asarray([0.0, 1.0, 3.0]), jnp.asarray([0, 2, 2]), 0.1, 0.7)
    np.testing.assert_allclose(np.asarray(sparse), [0.1, 0.1, 0.7], rtol=1e-6)


def test_merge_targets_floor():
    targets = merge_targets(jnp.asarray([0.7, 0.1, 0.5]), jnp.asarray([30, 9, 3]))
    assert np.asarray(targets).tolist() == [21, 0, 1]


def test_partition_labels_protected_and_unknown():
    cfg = small_config()
    depth = jnp.asarray(np.linspace(0.5, 3.0, 16), jnp.float32)
    known = jnp.asarray([True] * 14 + [False] * 2)
    protected = jnp.zeros(16, bool).at[0].set(True)
    region, region_depth, ratio, target = partition(cfg, depth, known, protected)
    region = np.asarray(region)
    assert region[0] == PROTECTED
    assert (region[14:] == cfg.num_regions).all(), "unknown depth goes to its own slot"
    assert set(region[1:14]) <= set(range(cfg.num_regions))
    assert abs(float(ratio[cfg.num_regions]) - cfg.r_min) < 1e-6
    assert np.all(np.diff(np.asarray(region_depth)[: cfg.num_regions]) >= 0)
    assert abs(float(ratio[cfg.num_regions - 1]) - cfg.r_max) < 1e-6, "farthest region gets r_max"


def test_partition_off_is_one_uniform_region():
    cfg = small_config(use_depth_partition=False)
    depth = jnp.asarray(np.linspace(0.5, 3.0, 16), jnp.float32)
    region, _, ratio, target = partition(cfg, depth, jnp.ones(16, bool), jnp.zeros(16, bool))
    assert set(np.asarray(region).tolist()) == {0}
    assert abs(float(ratio[0]) - cfg.uniform_ratio) < 1e-6
    assert int(target[0]) == int(cfg.uniform_ratio * 16 + 1e-4)
    assert np.asarray(target)[1:].sum() == 0
