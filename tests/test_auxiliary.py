"""auxiliary.py: the wrist view's two-state machine over the predicted action chunk."""

import jax.numpy as jnp
import numpy as np
import pytest
from core_helpers import small_config

from depthcache_jax.auxiliary import aux_reduce, aux_transition, chunk_signals, spread_attention
from depthcache_jax.types import AUX_FULL, AUX_MERGE

CFG = small_config()


def chunk(motion, gripper):
    """A 6-step chunk moving ``motion`` per step along x with the given gripper commands."""
    actions = np.zeros((6, 7), np.float32)
    actions[:, 0] = motion
    actions[:, 6] = gripper
    return jnp.asarray(actions)


STABLE = np.full(6, -1.0)
CLOSING = np.linspace(-1.0, 1.0, 6)
MID = 0.5 * (CFG.aux_motion_low + CFG.aux_motion_high)


@pytest.mark.parametrize(
    ("mode", "motion", "gripper", "expected"),
    [
        (AUX_FULL, 0.8, STABLE, AUX_MERGE),  # transit → Merge
        (AUX_MERGE, 0.8, STABLE, AUX_MERGE),
        (AUX_MERGE, 0.0, CLOSING, AUX_FULL),  # grasp → Full-View
        (AUX_FULL, 0.0, CLOSING, AUX_FULL),
        (AUX_FULL, 0.0, STABLE, AUX_FULL),  # hovering: stay
        (AUX_MERGE, 0.0, STABLE, AUX_MERGE),
        (AUX_FULL, 0.8, CLOSING, AUX_FULL),  # moving while the gripper acts: stay
        (AUX_MERGE, 0.8, CLOSING, AUX_MERGE),
        (AUX_FULL, MID, STABLE, AUX_FULL),  # between the thresholds: hysteresis
        (AUX_MERGE, MID, CLOSING, AUX_MERGE),
    ],
)
def test_transitions(mode, motion, gripper, expected):
    actions = chunk(motion, gripper)
    in_force = jnp.asarray(gripper[0], jnp.float32)  # no change beyond the chunk itself
    got, now = aux_transition(CFG, jnp.asarray(mode, jnp.int32), in_force, actions)
    assert int(got) == expected
    assert float(now) == float(actions[0, 6])


@pytest.mark.parametrize(("in_force", "expected"), [(-1.0, AUX_FULL), (1.0, AUX_MERGE)])
def test_a_switch_between_chunks_counts_as_a_change(in_force, expected):
    """A constant 'close' chunk after an 'open' one is a grasp: Full-View while motion is small."""
    constant_close = chunk(0.0, np.full(6, 1.0))
    got, _ = aux_transition(CFG, jnp.asarray(AUX_MERGE), jnp.asarray(in_force), constant_close)
    assert int(got) == expected


def test_signals_use_the_configured_layout_and_ignore_nan():
    actions = np.zeros((4, 7), np.float32)
    actions[:, 1] = 0.3
    actions[:, 4] = 9.0  # rotation: not translation
    actions[0, 2] = np.nan
    motion, gripper_range = chunk_signals(CFG, jnp.asarray(actions))
    assert abs(float(motion) - 0.3) < 1e-6 and float(gripper_range) == 0.0
    _, with_force = chunk_signals(CFG, jnp.asarray(actions), 1.0)
    assert float(with_force) == 1.0, "the command in force joins the range"
    _, unknown = chunk_signals(CFG, jnp.asarray(actions), float("nan"))
    assert float(unknown) == 0.0, "an unknown command in force is ignored"


def test_merge_reduction_size_and_full_view_identity():
    tokens = jnp.asarray(np.random.default_rng(0).normal(size=(16, 8)).astype(np.float32))
    merged = np.asarray(aux_reduce(CFG, tokens, jnp.asarray(AUX_MERGE)))
    kept = (merged == np.arange(16)).sum()
    assert kept == 16 - int(CFG.aux_merge_ratio * 16)
    full = np.asarray(aux_reduce(CFG, tokens, jnp.asarray(AUX_FULL)))
    np.testing.assert_array_equal(full, np.arange(16))


# Thresholds that are exact in float32, so the comparisons are tested on their boundary.
EXACT = CFG.replace(aux_motion_high=0.5, aux_motion_low=0.25, aux_gripper_change=0.5)
HALF_RANGE = np.array([-0.25, 0.25, -0.25, 0.25, -0.25, 0.25])  # range exactly 0.5


@pytest.mark.parametrize(
    ("mode", "motion", "gripper", "expected"),
    [
        (AUX_FULL, 0.5, STABLE, AUX_FULL),  # motion must exceed aux_motion_high
        (AUX_FULL, 0.75, HALF_RANGE, AUX_MERGE),  # a range equal to aux_gripper_change is stable
        (AUX_MERGE, 0.25, CLOSING, AUX_MERGE),  # motion must be below aux_motion_low
        (AUX_MERGE, 0.125, CLOSING, AUX_FULL),
    ],
)
def test_thresholds_are_strict_where_documented(mode, motion, gripper, expected):
    in_force = jnp.asarray(gripper[0], jnp.float32)
    got, _ = aux_transition(EXACT, jnp.asarray(mode, jnp.int32), in_force, chunk(motion, gripper))
    assert int(got) == expected


def test_unknown_first_command_is_recorded_as_zero():
    actions = np.asarray(chunk(0.0, STABLE)).copy()
    actions[0, 6] = np.nan
    _, now = aux_transition(CFG, jnp.asarray(AUX_FULL), jnp.asarray(-1.0), jnp.asarray(actions))
    assert float(now) == 0.0


@pytest.mark.parametrize(
    ("mode", "motion", "gripper", "expected"),
    [
        (AUX_MERGE, 0.0, STABLE, AUX_FULL),  # the slow final approach leaves Merge
        (AUX_MERGE, MID, STABLE, AUX_MERGE),  # between the thresholds: still hysteresis
        (AUX_MERGE, 0.0, CLOSING, AUX_FULL),  # a grasp as before
        (AUX_FULL, 0.8, STABLE, AUX_MERGE),  # transit as before
    ],
)
def test_full_when_slow_leaves_merge_on_small_motion(mode, motion, gripper, expected):
    cfg = small_config(aux_full_when_slow=True)
    in_force = jnp.asarray(gripper[0], jnp.float32)
    got, _ = aux_transition(cfg, jnp.asarray(mode, jnp.int32), in_force, chunk(motion, gripper))
    assert int(got) == expected


# ---- aux_protect: the wrist patches the model attends to stay whole (docs/paper-gaps.md) -----------


def test_spread_attention_gives_each_patch_its_groups_share():
    """Against a loop written out: a slot's attention over the patches merged into it, equally."""
    rng = np.random.default_rng(3)
    previous = np.array([0, 0, 2, 2, 2, 5, 5, 7, 8, 8, 8, 8, 12, 13, 13, 15])
    attention = np.where(previous == np.arange(16), rng.uniform(size=16), 0.0).astype(np.float32)
    want = np.zeros(16, np.float32)
    for patch in range(16):
        group = previous[patch]
        want[patch] = attention[group] / np.count_nonzero(previous == group)
    got = spread_attention(jnp.asarray(attention), jnp.asarray(previous, jnp.int32))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    np.testing.assert_allclose(got.sum(), attention.sum(), rtol=1e-6)  # nothing is lost
    identity = jnp.arange(16, dtype=jnp.int32)
    np.testing.assert_array_equal(spread_attention(jnp.asarray(attention), identity), attention)


def test_aux_protect_keeps_attended_patches_whole_at_the_same_count():
    cfg = CFG.replace(aux_protect=True)
    rng = np.random.default_rng(0)
    tokens = jnp.asarray(rng.normal(size=(16, 8)).astype(np.float32))
    attention = np.full(16, 0.01, np.float32)
    attention[[3, 9]] = 1.0  # μ + σ of this view: only these two exceed it
    assert (attention > attention.mean() + attention.std()).sum() == 2
    merged = np.asarray(
        aux_reduce(cfg, tokens, jnp.asarray(AUX_MERGE), None, jnp.asarray(attention))
    )
    for patch in (3, 9):
        assert merged[patch] == patch and (merged == patch).sum() == 1, "an attended patch merged"
    kept = (merged == np.arange(16)).sum()
    assert kept == 16 - int(cfg.aux_merge_ratio * 16), "the Merge count changed"
    uniform = CFG.replace(aux_protect=False)
    plain = np.asarray(aux_reduce(uniform, tokens, jnp.asarray(AUX_MERGE)))
    assert (plain[[3, 9]] != [3, 9]).any() or (np.bincount(plain, minlength=16)[[3, 9]] > 1).any()
    off = aux_reduce(uniform, tokens, jnp.asarray(AUX_MERGE), None, jnp.asarray(attention))
    np.testing.assert_array_equal(np.asarray(off), plain)  # the switch off ignores the attention


def test_aux_protect_spreads_slot_attention_over_the_previous_topology():
    """Slot attention on a merged previous topology protects every patch of an attended group,
    each at its share (the NumPy spread written out), and Full-View ignores it."""
    cfg = CFG.replace(aux_protect=True)
    rng = np.random.default_rng(1)
    tokens = jnp.asarray(rng.normal(size=(16, 8)).astype(np.float32))
    previous = np.array([0, 0, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15], np.int32)
    slots = np.full(16, 0.01, np.float32)
    slots[1] = 0.0  # patch 1 was merged into slot 0: its slot carries no attention of its own
    slots[0] = 2.0  # one attended slot over two patches: each patch gets 1.0
    per_patch = slots[previous] / np.bincount(previous, minlength=16)[previous]
    want_protected = per_patch > per_patch.mean() + per_patch.std()
    assert list(np.flatnonzero(want_protected)) == [0, 1]
    merged = np.asarray(
        aux_reduce(
            cfg, tokens, jnp.asarray(AUX_MERGE), None, jnp.asarray(slots), jnp.asarray(previous)
        )
    )
    for patch in (0, 1):
        assert merged[patch] == patch and (merged == patch).sum() == 1, "an attended patch merged"
    assert (merged == np.arange(16)).sum() == 16 - int(cfg.aux_merge_ratio * 16)
    full = aux_reduce(
        cfg, tokens, jnp.asarray(AUX_FULL), None, jnp.asarray(slots), jnp.asarray(previous)
    )
    np.testing.assert_array_equal(np.asarray(full), np.arange(16))
