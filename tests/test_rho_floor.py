"""`rho_floor`: the wrist's Merge count held so that the episode's running ρ stays at a floor.

The reference is the rule written out in NumPy: with ``u`` the tokens a frame keeps if the wrist
does not merge and ``c`` the credit Σ (kept − floor · N) of the earlier frames, a Merge frame
removes R = clip(⌊c + u − floor · N⌋, 0, ⌊aux_merge_ratio · N_wrist⌋) wrist tokens.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from core_helpers import DIM, GRID, attention_on, make_frame, small_config, transit_chunk

import depthcache_jax as dc
from depthcache_jax.auxiliary import aux_allowance
from depthcache_jax.cache import _restart_warmup
from depthcache_jax.config import DepthCacheConfig, ViewSpec

STEPS = 24


@functools.cache
def episode(seed: int = 0) -> tuple:
    """A static scene, the wrist in transit from frame 1 on (frame 0 is Full-View: the command in
    force before it is unknown), so the primary view warms up, ramps and converges."""
    cfg = small_config()
    rng = np.random.default_rng(seed)
    chunk = transit_chunk(cfg)
    return tuple(
        make_frame(cfg, rng, attention=attention_on(cfg, [9]), actions=chunk) for _ in range(STEPS)
    )


@functools.cache
def rollout(floor: float | None) -> list:
    cfg = small_config(rho_floor=floor)
    step = jax.jit(functools.partial(dc.step, cfg))
    state, rows = dc.init(cfg), []
    for frame in episode():
        reduced, state = step(state, frame)
        rows.append((reduced, state))
    return rows


def counts(reduced, cfg) -> tuple[int, int]:
    """(primary, wrist) kept tokens of one output."""
    mask = np.asarray(reduced.mask)
    start = cfg.view_offsets[1]
    return int(mask[:start].sum()), int(mask[start:].sum())


# Floors whose floor · N (N = 32) is exact in binary, so float32 and the reference agree exactly at
# the integer boundaries of ⌊·⌋.
@pytest.mark.parametrize("floor, binds", [(0.5625, False), (0.75, True), (0.875, True)])
def test_the_wrist_removes_what_the_floor_allows_and_the_credit_follows(floor, binds):
    """Frame by frame against the rule in NumPy. This episode runs at ρ 0.66 at the fixed ratio:
    a floor of 0.5625 never binds (every Merge frame removes the full count), 0.75 binds once
    frame 0's Full-View credit is spent, 0.875 on most frames; the credit never ends a frame on which the
    wrist merged below zero."""
    cfg = small_config(rho_floor=floor)
    wrist = cfg.views[1].num_patches
    cap = math.floor(cfg.aux_merge_ratio * wrist + 1e-4)
    credit, bound = 0.0, 0
    for t, (reduced, state) in enumerate(rollout(floor)):
        primary, kept_wrist = counts(reduced, cfg)
        unmerged = primary + wrist
        room = math.floor(credit + unmerged - floor * cfg.num_tokens)
        want = 0 if t == 0 else min(max(room, 0), cap)  # frame 0 is Full-View
        assert wrist - kept_wrist == want, f"t={t}"
        credit += primary + kept_wrist - floor * cfg.num_tokens
        np.testing.assert_allclose(float(state.token_credit), credit, rtol=1e-6, atol=1e-4)
        if want:
            assert credit >= 0, f"t={t}: the running mean fell below the floor"
        bound += t > 0 and want < cap
    assert bool(bound) == binds


def test_floor_zero_is_the_fixed_ratio_and_floor_one_never_merges_the_wrist():
    cfg = small_config()
    fixed, zero, one = rollout(None), rollout(0.0), rollout(1.0)
    for t in range(STEPS):
        chex.assert_trees_all_equal(zero[t][0], fixed[t][0])
        assert counts(one[t][0], cfg) == (counts(fixed[t][0], cfg)[0], cfg.views[1].num_patches)
    assert any(counts(fixed[t][0], cfg)[1] < cfg.views[1].num_patches for t in range(STEPS))


def test_the_credit_is_carried_only_with_a_floor_and_survives_a_reinitialization():
    assert dc.init(small_config()).token_credit.shape == (0,)
    assert dc.init(small_config(rho_floor=0.7, use_auxiliary=False)).token_credit.shape == (0,)
    cfg = small_config(rho_floor=0.7)
    state = rollout(0.7)[10][1]
    assert float(state.token_credit) != 0.0
    assert float(_restart_warmup(cfg, state).token_credit) == float(state.token_credit)


def test_scan_and_vmap_compile_once_and_match_the_loop():
    cfg = small_config(rho_floor=0.75)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *episode())

    @jax.jit
    @chex.assert_max_traces(n=1)
    def scan(state, frames):
        return jax.lax.scan(lambda s, f: dc.step(cfg, s, f)[::-1], state, frames)

    final, outs = scan(dc.init(cfg), stacked)
    rows = rollout(0.75)
    for t in range(STEPS):
        np.testing.assert_array_equal(np.asarray(outs.mask)[t], np.asarray(rows[t][0].mask))
    assert float(final.token_credit) == pytest.approx(float(rows[-1][1].token_credit), abs=1e-4)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), (rows[5][1], episode()[6]))
    out_b, state_b = jax.jit(jax.vmap(functools.partial(dc.step, cfg)))(*batch)
    np.testing.assert_array_equal(np.asarray(out_b.mask)[1], np.asarray(rows[6][0].mask))
    assert state_b.token_credit.shape == (2,)


def test_two_wrist_views_share_the_allowance_by_size_each_within_its_cap():
    """N = 16 + 16 + 4: room 10 is split 8 / 2 by patches (⌊10·16/20⌋, ⌊10·4/20⌋); room 30 is
    clipped to the caps ⌊0.5·16⌋ = 8 and ⌊0.5·4⌋ = 2; a negative room removes nothing."""
    views = (
        ViewSpec("base_0_rgb", "primary", GRID, DIM, (16, 16)),
        ViewSpec("left_wrist_0_rgb", "auxiliary", GRID, DIM, None),
        ViewSpec("right_wrist_0_rgb", "auxiliary", (2, 2), DIM, None),
    )
    cfg = DepthCacheConfig(views=views, aux_merge_ratio=0.5, rho_floor=0.5)
    allowance = lambda credit, unmerged: [  # noqa: E731
        int(x) for x in aux_allowance(cfg, jnp.float32(credit), jnp.int32(unmerged))
    ]
    assert allowance(10.0, 18) == [8, 2]  # room = 10 + 18 − 18
    assert allowance(-2.0, 30) == [8, 2]  # room 10
    assert allowance(0.0, 23) == [4, 1]  # room 5: ⌊5·16/20⌋, ⌊5·4/20⌋
    assert allowance(30.0, 36) == [8, 2]
    assert allowance(-5.0, 18) == [0, 0]


def test_a_floor_outside_zero_to_one_names_the_field():
    with pytest.raises(ValueError, match=r"rho_floor: expected a number in \[0, 1\], got 1.2"):
        small_config(rho_floor=1.2)
