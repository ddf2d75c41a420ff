"""schedule.py: eq. (2), the depth history, static detection, eq. (3) and eq. (4) vs NumPy."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax.config import DepthCacheConfig
from depthcache_jax.schedule import (
    moving_patches,
    push_history,
    regions_to_restore,
    reinit_score,
    scheduled_merges,
)


@given(st.lists(st.integers(0, 200), min_size=4, max_size=4), st.integers(1, 9))
def test_eq2_matches_formula(targets, window):
    for progress in range(window + 3):
        got = scheduled_merges(jnp.asarray(targets), jnp.full(4, progress), window)
        want = [int(np.floor(min(progress, window) / window * m + 1e-9)) for m in targets]
        assert np.asarray(got).tolist() == want
    # Monotone in progress and exactly the target at convergence.
    final = scheduled_merges(jnp.asarray(targets), jnp.full(4, window), window)
    assert np.asarray(final).tolist() == targets


def test_history_ring_buffer_and_motion():
    history = jnp.zeros((3, 2))
    valid = jnp.zeros((3, 2), bool)
    head = jnp.asarray(0)
    for depth in ([1.0, 2.0], [1.0, 2.05], [1.0, 2.0], [1.004, 2.0]):
        history, valid, head = push_history(
            history, valid, head, jnp.asarray(depth), jnp.ones(2, bool)
        )
    assert int(head) == 1
    np.testing.assert_allclose(np.asarray(history)[:, 0], [1.004, 1.0, 1.0], rtol=1e-6)
    assert np.asarray(moving_patches(history, valid, 0.01)).tolist() == [False, True]


@given(st.integers(0, 2**31 - 1), st.floats(0.0, 1.0))
def test_motion_matches_reference(seed, known_share):
    """Depth range over the known history entries ≥ ε, with holes anywhere in the history."""
    rng = np.random.default_rng(seed)
    history = rng.uniform(0.5, 0.52, size=(5, 40)).astype(np.float32)
    valid = rng.uniform(size=(5, 40)) < known_share
    got = np.asarray(moving_patches(jnp.asarray(history), jnp.asarray(valid), 0.01))
    for patch in range(40):
        values = history[valid[:, patch], patch]
        want = len(values) >= 2 and values.max() - values.min() >= np.float32(0.01)
        assert bool(got[patch]) == want, patch


def test_unknown_entries_never_move():
    history = jnp.asarray([[1.0], [0.0], [5.0]])
    valid = jnp.asarray([[True], [False], [False]])
    assert not bool(moving_patches(history, valid, 0.01)[0]), "fewer than two known entries"


@given(st.integers(0, 2**31 - 1), st.floats(0.0, 1.0))
def test_eq3_matches_reference(seed, gamma):
    rng = np.random.default_rng(seed)
    region = rng.integers(-1, 4, size=40)
    moving = rng.uniform(size=40) < rng.uniform()
    restore, share = regions_to_restore(jnp.asarray(region), jnp.asarray(moving), 4, gamma)
    for k in range(4):
        inside = region == k
        want_share = (moving & inside).sum() / max(inside.sum(), 1)
        assert abs(float(share[k]) - want_share) < 1e-6
        assert bool(restore[k]) == bool(inside.any() and np.float32(want_share) > np.float32(gamma))


def test_eq4_mean_over_known_attended_patches():
    depth = jnp.asarray([1.0, 1.5, 2.0, 9.0])
    init = jnp.asarray([1.0, 1.0, 1.0, 1.0])
    attended = jnp.asarray([True, True, False, True])
    known = jnp.asarray([True, True, True, False])  # patch 3 is a hole now: ignored
    score = reinit_score(depth, known, init, jnp.ones(4, bool), attended)
    assert abs(float(score) - 0.25) < 1e-6
    empty = reinit_score(depth, known, init, jnp.ones(4, bool), jnp.zeros(4, bool))
    assert float(empty) == 0.0


def test_eq4_variants_ignore_the_arm_coming_closer():
    init = jnp.asarray([1.0, 1.0, 1.0, 1.0])
    # Patch 0 unchanged, 1 came 0.5 m closer (the arm in front), 2 moved 0.3 m away (the target
    # left), 3 came 5 mm closer (within occlusion_eps: not an occluder).
    depth = jnp.asarray([1.0, 0.5, 1.3, 0.995])
    args = (depth, jnp.ones(4, bool), init, jnp.ones(4, bool), jnp.ones(4, bool))
    assert abs(float(reinit_score(*args)) - (0.5 + 0.3 + 0.005) / 4) < 1e-6  # the paper's |Δd|
    assert abs(float(reinit_score(*args, "increase")) - 0.3 / 4) < 1e-6
    unoccluded = reinit_score(*args, "unoccluded", occlusion_eps=0.01)
    assert abs(float(unoccluded) - (0.3 + 0.005) / 3) < 1e-6
    with pytest.raises(ValueError, match="change"):
        reinit_score(*args, "relative")


def test_reinit_change_is_a_checked_config_choice():
    assert DepthCacheConfig(reinit_change="increase").reinit_change == "increase"
    with pytest.raises(ValueError, match="reinit_change"):
        DepthCacheConfig(reinit_change="decrease")
