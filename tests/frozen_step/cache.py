"""DepthCache's `init` and `step`: the stages composed, and nothing else.

One `step` is one model call. The primary view runs the cycle
warmup (N frames, pass-through) → partition → progressive merge → change detection → (restore a
region | re-initialize); every auxiliary view follows the two-state machine. Both phases are
`branch.cond` branches: on the CPU only the live branch runs; on a GPU both run and the result is
selected (no host round trip), which is also what ``vmap`` does everywhere.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from depthcache_jax.config import DepthCacheConfig
from depthcache_jax.partition import partition
from depthcache_jax.protection import protection_set
from depthcache_jax.schedule import (
    moving_patches,
    push_history,
    regions_to_restore,
    reinit_score,
    scheduled_merges,
)
from depthcache_jax.types import (
    AUX_FULL,
    MERGING,
    PROTECTED,
    WARMUP,
    CacheState,
    Frame,
    Reduced,
    check_frame,
    check_state,
)

from . import branch
from .auxiliary import aux_reduce, aux_transition
from .depth import edge_strength, patch_depth, robot_patches
from .matching import merge_rounds, reduce_views
from .sanitize import rejoin, sanitize_views, split_out

_COUNTER_MAX = 2**31 - 2


def _bump(counter, amount=1):
    """Saturating counter increment (counters never wrap)."""
    return jnp.minimum(counter + amount, _COUNTER_MAX).astype(jnp.int32)


def init(cfg: DepthCacheConfig) -> CacheState:
    """The state before the first frame: warmup, identity topology, empty history, wrist Full-View.

    Example:
      >>> state = init(DepthCacheConfig())
      >>> state.assignment.shape, state.depth_history.shape
      ((256,), (5, 256))
    """
    patches = cfg.primary.num_patches
    slots = cfg.num_slots
    i32 = lambda: jnp.zeros((), jnp.int32)
    return CacheState(
        phase=jnp.asarray(WARMUP, jnp.int32),
        frame=i32(),
        warmup_count=i32(),
        attention_sum=jnp.zeros((patches,), jnp.float32),
        protected=jnp.zeros((patches,), bool),
        attention_protected=jnp.zeros((patches,), bool),
        region=jnp.zeros((patches,), jnp.int32),
        region_depth=jnp.zeros((slots,), jnp.float32),
        region_ratio=jnp.zeros((slots,), jnp.float32),
        region_target=jnp.zeros((slots,), jnp.int32),
        region_progress=jnp.zeros((slots,), jnp.int32),
        region_merged=jnp.zeros((slots,), jnp.int32),
        restored=jnp.zeros((slots,), bool),
        assignment=jnp.arange(patches, dtype=jnp.int32),
        depth_history=jnp.zeros((cfg.history, patches), jnp.float32),
        history_valid=jnp.zeros((cfg.history, patches), bool),
        history_head=i32(),
        init_depth=jnp.zeros((patches,), jnp.float32),
        init_valid=jnp.zeros((patches,), bool),
        aux_mode=jnp.asarray(AUX_FULL, jnp.int32),
        aux_gripper=jnp.zeros((), jnp.float32),
        # Not in the frozen step: the live CacheState gained this field later (issue 35's
        # `aux_protect`); the comparison skips it (tests/test_step_cost.py, NEW_FIELDS).
        aux_assignment=jnp.zeros((0,), jnp.int32),
        aux_age=jnp.zeros((0,), jnp.int32),
        token_credit=jnp.zeros((0,), jnp.float32),
        reinit_count=i32(),
        reinit_score=jnp.zeros((), jnp.float32),
        restore_count=i32(),
        nonfinite_count=i32(),
    )


@functools.cache
def state_spec(cfg: DepthCacheConfig) -> CacheState:
    """The abstract `CacheState` of ``cfg`` (shapes and dtypes of `init`), cached per config."""
    return jax.eval_shape(functools.partial(init, cfg))


def _restart_warmup(cfg: DepthCacheConfig, state: CacheState) -> CacheState:
    """Back to warmup (eq. (4) fired): a fresh cycle that keeps only what outlives a cycle — the
    frame counter, the depth history, the wrist machine and the diagnostics counters."""
    return init(cfg).replace(
        frame=state.frame,
        depth_history=state.depth_history,
        history_valid=state.history_valid,
        history_head=state.history_head,
        init_depth=state.init_depth,
        init_valid=state.init_valid,
        aux_mode=state.aux_mode,
        aux_gripper=state.aux_gripper,
        restore_count=state.restore_count,
        nonfinite_count=state.nonfinite_count,
        reinit_count=_bump(state.reinit_count),
        reinit_score=state.reinit_score,
    )


def _warmup_step(cfg, state: CacheState, signals) -> CacheState:
    """Accumulate attention; after the N-th frame build P, the regions and their targets (t0)."""
    attention, depth, known, steady, edge, _, _, _, _ = signals
    waiting = state.replace(
        warmup_count=state.warmup_count + 1,
        attention_sum=state.attention_sum + attention,
        reinit_score=jnp.zeros((), jnp.float32),
    )

    def initialize(state: CacheState) -> CacheState:
        protected, attended = protection_set(
            state.attention_sum,
            edge,
            known,
            num_std=cfg.attention_std,
            edge_threshold=cfg.edge_threshold,
            enabled=cfg.use_protection,
        )
        region, region_depth, region_ratio, region_target = partition(cfg, depth, known, protected)
        zeros = jnp.zeros((cfg.num_slots,), jnp.int32)
        return state.replace(
            phase=jnp.asarray(MERGING, jnp.int32),
            protected=protected,
            attention_protected=attended,
            region=region,
            region_depth=region_depth,
            region_ratio=region_ratio,
            region_target=region_target,
            region_progress=zeros,
            region_merged=zeros,
            restored=jnp.zeros((cfg.num_slots,), bool),
            assignment=jnp.arange(cfg.primary.num_patches, dtype=jnp.int32),
            init_depth=depth,
            init_valid=steady,
        )

    # Protection and K-Means run only on the N-th frame on the CPU at batch 1 (see `branch.cond`).
    return branch.cond(waiting.warmup_count >= cfg.warmup_frames, initialize, lambda s: s, waiting)


def _merging_step(cfg, state: CacheState, signals) -> CacheState:
    """Restore moving regions (eq. (3)), add this frame's merges (eq. (2)), or re-init (eq. (4)).

    Excluded patches (``bad``: non-finite tokens, see `depthcache_jax.sanitize`, and with
    ``cfg.robot_split`` the patches under the robot) sit out this frame's matching: they are split
    out of their groups, the other members merge as usual, and the carried topology takes them
    back into their groups afterwards.
    """
    _, depth, _, steady, _, moving, tokens, bad, carrying = signals
    slots = cfg.num_slots
    identity = jnp.arange(cfg.primary.num_patches, dtype=jnp.int32)
    if cfg.use_restore and cfg.restore_scope == "region":
        restore, _ = regions_to_restore(state.region, moving, slots, cfg.restore_fraction)
    else:
        restore = jnp.zeros((slots,), bool)
    in_restored = (state.region >= 0) & restore[jnp.clip(state.region, 0, slots - 1)]
    assignment = jnp.where(in_restored, identity, state.assignment)
    merged = jnp.where(restore, 0, state.region_merged)
    advance = jnp.minimum(state.region_progress + 1, cfg.merge_window)
    if not cfg.use_progressive:
        advance = jnp.full_like(advance, cfg.merge_window)
    progress = jnp.where(restore, 0, advance).astype(jnp.int32)
    wanted = scheduled_merges(state.region_target, progress, cfg.merge_window) - merged
    split, new_rep = split_out(assignment, bad)
    region = jnp.where(bad, PROTECTED, state.region)
    matched, made = merge_rounds(tokens, split, region, wanted, cfg.rounds)
    assignment = rejoin(assignment, matched, bad, new_rep)
    stepped = state.replace(
        region_progress=progress,
        region_merged=(merged + made).astype(jnp.int32),
        restored=restore,
        assignment=assignment,
        restore_count=_bump(state.restore_count, (restore & ~state.restored).sum()),
    )
    if not cfg.use_reinit:
        return stepped
    score = reinit_score(
        depth,
        steady,
        state.init_depth,
        state.init_valid,
        state.attention_protected,
        cfg.reinit_change,
        cfg.static_eps,
    )
    fire = (score > cfg.reinit_threshold) & ~carrying
    stepped = stepped.replace(reinit_score=score.astype(jnp.float32))
    return branch.select_tree(fire, _restart_warmup(cfg, stepped), stepped)


def _primary_signals(cfg: DepthCacheConfig, state: CacheState, frame: Frame, tokens, bad):
    """The primary view's signals for this frame's phase step, and the state with this frame's
    patch depths pushed into the history.

    Returns:
      ``(state, (attention, depth, known, steady, edge, moving, tokens, excluded, carrying))``.
    """
    index = cfg.primary_index
    view = cfg.primary
    raw_depth = frame.depth[index]
    depth, known, fraction = patch_depth(
        raw_depth, view.grid, cfg.depth_reduce, cfg.min_valid_fraction
    )
    # Robot self-filtering: the robot's own body is not the scene (docs/paper-gaps.md). Its patches
    # leave change detection and the depth statistics of initialization (K-Means, P_edge).
    robot = jnp.zeros_like(known)
    if cfg.robot_filter and frame.robot is not None:
        robot = robot_patches(frame.robot, view.grid, cfg.robot_patch_fraction)
    known = known & ~robot
    # Change detection (history, eq. (3), eq. (4)) trusts only (nearly) hole-free patches.
    steady = known & (fraction >= cfg.change_valid_fraction)
    edge = jnp.where(known, edge_strength(raw_depth, view.grid, cfg.edge_relative), 0.0)
    offset = cfg.view_offsets[index]
    attention = frame.attention[offset : offset + view.num_patches].astype(jnp.float32)
    # Attention is a non-negative statistic; a corrupted value must not poison the μ + σ threshold.
    attention = jnp.maximum(jnp.nan_to_num(attention, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    history, history_valid, head = push_history(
        state.depth_history, state.history_valid, state.history_head, depth, steady
    )
    moving = moving_patches(history, history_valid, cfg.static_eps) & ~robot
    carrying = jnp.asarray(frame.carrying, bool)
    state = state.replace(depth_history=history, history_valid=history_valid, history_head=head)
    # Patches that sit out this frame's merging: non-finite tokens, the robot's (robot_split) and,
    # where eq. (3) restores only the moving part of a region, the moving ones.
    excluded = bad | (robot if cfg.robot_split else jnp.zeros_like(robot))
    if cfg.use_restore and cfg.restore_scope == "moving":
        excluded = excluded | moving
    signals = (attention, depth, known, steady, edge, moving, tokens, excluded, carrying)
    return state, signals


def step(cfg: DepthCacheConfig, state: CacheState, frame: Frame) -> tuple[Reduced, CacheState]:
    """One DepthCache step: compress this frame's tokens and advance the state.

    Pure and shape-stable: ``jax.jit(step, static_argnums=0)`` compiles once per config and frame
    shapes, and works under ``jax.vmap`` (a batch of robots) and ``lax.scan`` (an episode).

    Args:
      cfg: the static config.
      state: the carried `CacheState` (from `init` or the previous step).
      frame: this step's `Frame` (tokens and depth of every view, the previous call's attention and
        action chunk, and whether the gripper carries an object).

    Returns:
      ``(reduced, state)``: the fixed-capacity `Reduced` over all views, and the next state.

    Example:
      >>> cfg = DepthCacheConfig()
      >>> reduced, state = jax.jit(step, static_argnums=0)(cfg, init(cfg), frame)  # doctest: +SKIP
    """
    check_frame(cfg, frame)
    check_state(state_spec(cfg), state)
    index = cfg.primary_index
    # Non-finite tokens: replaced, never merged, counted (see `depthcache_jax.sanitize`).
    clean, bad, num_bad = sanitize_views(tuple(frame.tokens))
    tokens = clean[index]
    state, signals = _primary_signals(cfg, state, frame, tokens, bad[index])
    excluded = signals[7]
    state = branch.cond(
        state.phase == WARMUP,
        lambda s: _warmup_step(cfg, s, signals),
        lambda s: _merging_step(cfg, s, signals),
        state,
    )

    aux_mode, aux_gripper = state.aux_mode, state.aux_gripper
    if cfg.use_auxiliary and cfg.auxiliary_indices:
        aux_mode, aux_gripper = aux_transition(
            cfg, state.aux_mode, state.aux_gripper, frame.actions
        )
    assignments = []
    for position, (spec, view_tokens) in enumerate(zip(cfg.views, clean, strict=True)):
        identity = jnp.arange(spec.num_patches, dtype=jnp.int32)
        if position == index:
            # The carried topology keeps excluded patches in their groups (`sanitize.rejoin`);
            # this frame's output takes them out.
            assignments.append(split_out(state.assignment, excluded)[0])
        elif cfg.use_auxiliary:
            assignments.append(aux_reduce(cfg, view_tokens, aux_mode, bad[position]))
        else:
            assignments.append(identity)
    reduced = reduce_views(clean, tuple(assignments), num_nonfinite=num_bad)
    state = state.replace(
        aux_mode=aux_mode,
        aux_gripper=aux_gripper,
        frame=_bump(state.frame),
        nonfinite_count=_bump(state.nonfinite_count, num_bad),
    )
    return reduced, state
