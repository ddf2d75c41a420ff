"""DepthCache's `init` and `step`: the stages composed, and nothing else.

One `step` is one model call. The primary view runs the cycle
warmup (N frames, pass-through) → partition → progressive merge → change detection → (restore a
region | re-initialize); every auxiliary view follows the two-state machine. Both phases are
`branch.cond` branches: on the CPU only the live branch runs; on a GPU both run and the result is
selected (no host round trip), which is also what ``vmap`` does everywhere.

Two kinds of frame (docs/step-cost.md). A *steady* frame (warmup pass-through, or merging with no
merge scheduled) needs only the patch depth pushed into the history, the change tests, the
non-finite check and the carried topology applied as one segment mean per view. A *topology* frame
(initialization, merges added, restore, re-initialization) also does the heavy work, each part
under a `branch.cond` on a traced predicate, so a steady frame skips it on the CPU at batch 1:

* the depth-edge map P_edge, read only by initialization, is computed inside it;
* a frame with nothing scheduled matches nothing: the split of excluded patches, the bipartite
  rounds and the rejoin run only when some region wants merges, and inside `matching.merge_rounds`
  a round runs only while one still does;
* the non-finite check (one `isfinite` pass over every view) runs every frame; the replacement
  value is computed only when a token is non-finite, and written into those tokens' output slots
  only, never as a copy of every view (`_nonfinite_fill`).

Each skip is exact: the skipped work would have returned its input unchanged (tests/test_step_cost.py
runs this step against a frozen copy of the step before the split and asserts identical bits).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax import branch
from depthcache_jax.auxiliary import aux_allowance, aux_reduce, aux_transition
from depthcache_jax.config import DepthCacheConfig
from depthcache_jax.depth import edge_strength, patch_depth, robot_patches
from depthcache_jax.matching import group_tokens, merge_rounds, reduce_views
from depthcache_jax.partition import partition
from depthcache_jax.protection import protection_set
from depthcache_jax.sanitize import nonfinite_tokens, rejoin, split_out
from depthcache_jax.schedule import (
    moving_patches,
    push_history,
    regions_to_restore,
    reinit_score,
    scheduled_merges,
)
from depthcache_jax.types import (
    AUX_FULL,
    AUX_MERGE,
    MERGING,
    PROTECTED,
    WARMUP,
    CacheState,
    Frame,
    Reduced,
    check_frame,
    check_state,
)

_COUNTER_MAX = 2**31 - 2


def _bump(counter, amount=1):
    """Saturating counter increment (counters never wrap)."""
    return jnp.minimum(counter + amount, _COUNTER_MAX).astype(jnp.int32)


class _Signals(NamedTuple):
    """The primary view's per-frame signals that the phase steps read (all ``[P]`` unless noted)."""

    attention: Float[Array, " P"]  # this frame's attention (the previous call's), sanitized
    depth: Float[Array, " P"]  # patch depth, 0 where unknown
    known: Bool[Array, " P"]  # known depth and not under the robot
    steady: Bool[Array, " P"]  # trusted for change detection (history, eq. (3), eq. (4))
    raw_depth: Float[Array, "H W"]  # the pixel depth map (P_edge is computed from it at init)
    moving: Bool[Array, " P"]  # non-static over the history (eq. (3))
    tokens: Float[Array, "P D"]  # this frame's raw tokens (non-finite ones are excluded)
    excluded: Bool[Array, " P"]  # out of this frame's matching (non-finite, robot, moving)
    carrying: Bool[Array, ""]  # the gripper holds an object (gates eq. (4))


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
        aux_assignment=_aux_identity(cfg),
        aux_age=jnp.zeros(() if cfg.aux_reuse else (0,), jnp.int32),
        token_credit=jnp.zeros(() if cfg.holds_rho_floor else (0,), jnp.float32),
        reinit_count=i32(),
        reinit_score=jnp.zeros((), jnp.float32),
        restore_count=i32(),
        nonfinite_count=i32(),
    )


def _aux_identity(cfg: DepthCacheConfig) -> Int[Array, " N"]:
    """The wrist views' identity topology, carried only where `aux_protect` or `aux_reuse` reads
    it (else empty: a steady frame does not pay for a leaf nothing reads)."""
    if not cfg.carries_aux_topology:
        return jnp.zeros((0,), jnp.int32)
    views = [jnp.arange(cfg.views[i].num_patches, dtype=jnp.int32) for i in cfg.auxiliary_indices]
    return jnp.concatenate(views)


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
        aux_assignment=state.aux_assignment,
        aux_age=state.aux_age,
        token_credit=state.token_credit,
        restore_count=state.restore_count,
        nonfinite_count=state.nonfinite_count,
        reinit_count=_bump(state.reinit_count),
        reinit_score=state.reinit_score,
    )


def _warmup_step(cfg, state: CacheState, signals) -> CacheState:
    """Accumulate attention; after the N-th frame build P, the regions and their targets (t0)."""
    depth, known = signals.depth, signals.known
    waiting = state.replace(
        warmup_count=state.warmup_count + 1,
        attention_sum=state.attention_sum + signals.attention,
        reinit_score=jnp.zeros((), jnp.float32),
    )

    def initialize(state: CacheState) -> CacheState:
        # P_edge feeds only the protection set, so the edge map is computed here, not every frame.
        edge = edge_strength(signals.raw_depth, cfg.primary.grid, cfg.edge_relative)
        protected, attended = protection_set(
            state.attention_sum,
            jnp.where(known, edge, 0.0),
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
            init_valid=signals.steady,
        )

    # The edge map, protection and K-Means run only on the N-th frame on the CPU at batch 1 (see `branch.cond`).
    return branch.cond(waiting.warmup_count >= cfg.warmup_frames, initialize, lambda s: s, waiting)


def _merging_step(cfg, state: CacheState, signals) -> CacheState:
    """Restore moving regions (eq. (3)), add this frame's merges (eq. (2)), or re-init (eq. (4)).

    Excluded patches (``bad``: non-finite tokens, see `depthcache_jax.sanitize`, and with
    ``cfg.robot_split`` the patches under the robot) sit out this frame's matching: they are split
    out of their groups, the other members merge as usual, and the carried topology takes them
    back into their groups afterwards.
    """
    slots = cfg.num_slots
    bad = signals.excluded
    identity = jnp.arange(cfg.primary.num_patches, dtype=jnp.int32)
    if cfg.use_restore and cfg.restore_scope == "region":
        restore, _ = regions_to_restore(state.region, signals.moving, slots, cfg.restore_fraction)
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

    def merge(assignment):
        split, new_rep = split_out(assignment, bad)
        region = jnp.where(bad, PROTECTED, state.region)
        matched, made = merge_rounds(signals.tokens, split, region, wanted, cfg.rounds)
        return rejoin(assignment, matched, bad, new_rep), made

    # A frame with nothing scheduled matches nothing: without merges the split and the rejoin
    # give the carried topology back unchanged (`sanitize.rejoin`), so skipping them is exact.
    no_merge = lambda assignment: (assignment, jnp.zeros_like(wanted))
    assignment, made = branch.cond((wanted > 0).any(), merge, no_merge, assignment)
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
        signals.depth,
        signals.steady,
        state.init_depth,
        state.init_valid,
        state.attention_protected,
        cfg.reinit_change,
        cfg.static_eps,
    )
    fire = (score > cfg.reinit_threshold) & ~signals.carrying
    stepped = stepped.replace(reinit_score=score.astype(jnp.float32))
    return branch.select_tree(fire, _restart_warmup(cfg, stepped), stepped)


def _primary_signals(cfg: DepthCacheConfig, state: CacheState, frame: Frame, tokens, bad):
    """The primary view's signals for this frame's phase step, and the state with this frame's
    patch depths pushed into the history.

    Returns:
      ``(state, signals)``: the state with the history pushed, and the frame's `_Signals`.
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
    attention = _view_attention(cfg, frame, index)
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
    signals = _Signals(
        attention, depth, known, steady, raw_depth, moving, tokens, excluded, carrying
    )
    return state, signals


def _nonfinite_fill(tokens: tuple) -> tuple[tuple, tuple, jax.Array]:
    """The non-finite check of every frame, and the replacement only on frames that need it.

    `sanitize.sanitize_views` replaces every non-finite token by the mean of its view's finite
    tokens: two passes over each view and a copy of it, every frame. Here the check (one
    ``isfinite`` pass per view) runs every frame and the replacement value is computed under a
    `branch.cond` on "any token non-finite". The step then reads the raw tokens and writes the
    replacement into the non-finite tokens' output slots (`_replace_nonfinite`). This is exact: a
    non-finite token never merges (it is split out of the primary's groups and excluded from the
    wrist's matching), so it is alone in its output slot and in its matching slot, which no
    matching reads (it is no region's member); every other slot's sum never sees it.

    Returns:
      ``(non-finite mask per view, count, fill per view)``: ``fill`` is, per view, the ``[D]``
      float32 output token `sanitize_views` followed by `matching.reduce_views` gives a replaced
      token (zeros on a frame without a non-finite token, where no slot reads it).
    """
    bad = tuple(nonfinite_tokens(view_tokens) for view_tokens in tokens)
    count = jnp.asarray(sum(mask.sum() for mask in bad), jnp.int32)

    def fills(views):
        return tuple(_fill_value(v, mask) for v, mask in zip(views, bad, strict=True))

    def no_fills(views):
        return tuple(jnp.zeros(v.shape[1:], jnp.float32) for v in views)

    return bad, count, branch.cond(count > 0, fills, no_fills, tuple(tokens))


def _fill_value(tokens: Float[Array, "N D"], bad: Bool[Array, " N"]) -> Float[Array, " D"]:
    """The output token of a replaced non-finite token: `sanitize.sanitize_tokens`' replacement
    (the mean of the finite tokens, float32, cast to the tokens' dtype; its expression, given the
    mask already computed, so no second ``isfinite`` pass and no full copy of the view), as
    `matching.reduce_views` emits it (a group of one). tests/test_step_cost.py checks it against
    `sanitize_tokens`."""
    finite = jnp.where(bad[:, None], 0.0, tokens.astype(jnp.float32))
    count = jnp.maximum((~bad).sum(), 1).astype(jnp.float32)
    fill = jnp.nan_to_num(finite.sum(axis=0) / count, nan=0.0, posinf=0.0, neginf=0.0)
    row = fill.astype(tokens.dtype)[None]
    return group_tokens(row, jnp.zeros((1,), jnp.int32))[0][0]


def _replace_nonfinite(reduced: Reduced, bad: tuple, fill: tuple) -> Reduced:
    """Writes each view's replacement token into its non-finite tokens' slots (one fused select
    with the output's own pass)."""
    rows = [jnp.broadcast_to(f, (m.shape[0], f.shape[0])) for m, f in zip(bad, fill, strict=True)]
    bad_slot = jnp.concatenate(bad)[:, None]
    tokens = jnp.where(bad_slot, jnp.concatenate(rows).astype(reduced.tokens.dtype), reduced.tokens)
    return reduced.replace(tokens=tokens)


def _view_attention(cfg: DepthCacheConfig, frame: Frame, position: int) -> Float[Array, " N"]:
    """View ``position``'s slice of the frame's attention, float32 and sanitized: attention is a
    non-negative statistic, and a corrupted value must not poison the μ + σ threshold."""
    offset = cfg.view_offsets[position]
    attention = frame.attention[offset : offset + cfg.views[position].num_patches]
    attention = attention.astype(jnp.float32)
    return jnp.maximum(jnp.nan_to_num(attention, nan=0.0, posinf=0.0, neginf=0.0), 0.0)


def _aux_views(cfg: DepthCacheConfig, state: CacheState, frame: Frame, bad, aux_mode, wanted=None):
    """Every auxiliary view's topology for this frame, and the state's carried wrist topology.

    With `aux_reuse`, a Merge frame that follows a Merge frame takes the carried topology (its
    non-finite tokens split out, `sanitize.split_out`) until it has been reused ``aux_reuse``
    times; otherwise the view is matched afresh (`aux_reduce`), removing ``wanted[k]`` tokens from
    the k-th auxiliary view where given (`rho_floor`; a reused topology keeps its own count).

    Returns:
      ``({position: assignment [N_v]}, state)``.
    """
    reuse = jnp.asarray(False)
    if cfg.aux_reuse:
        reuse = (state.aux_mode == AUX_MERGE) & (aux_mode == AUX_MERGE)
        reuse = reuse & (state.aux_age < cfg.aux_reuse)
    out, start = {}, 0
    wanted = wanted or (None,) * len(cfg.auxiliary_indices)
    for position, count in zip(cfg.auxiliary_indices, wanted, strict=True):
        num = cfg.views[position].num_patches
        carried = state.aux_assignment[start : start + num] if cfg.carries_aux_topology else None
        attention = _view_attention(cfg, frame, position) if cfg.aux_protect else None
        fresh = lambda p=position, a=attention, c=carried, w=count: aux_reduce(
            cfg, frame.tokens[p], aux_mode, bad[p], a, c, w
        )
        if cfg.aux_reuse:
            out[position] = branch.cond(
                reuse, lambda c=carried, p=position: split_out(c, bad[p])[0], fresh
            )
        else:
            out[position] = fresh()
        start += num
    if cfg.carries_aux_topology:
        state = state.replace(aux_assignment=jnp.concatenate([out[p] for p in out]))
    if cfg.aux_reuse:
        state = state.replace(aux_age=jnp.where(reuse, state.aux_age + 1, 0).astype(jnp.int32))
    return out, state


def _kept_without_aux(cfg: DepthCacheConfig, primary: Int[Array, " P"]) -> Int[Array, ""]:
    """The tokens this frame keeps if no auxiliary view merges: the primary view's groups (each
    representative is its own entry of ``primary``) and every other view's patches."""
    groups = jnp.sum(primary == jnp.arange(primary.shape[0], dtype=primary.dtype))
    return (groups + cfg.num_tokens - primary.shape[0]).astype(jnp.int32)


def _credit(cfg: DepthCacheConfig, credit: Float[Array, ""], kept: Int[Array, ""]):
    """`CacheState.token_credit` after a frame that kept ``kept`` tokens (saturating at ±2^24 so
    an endless session never reaches inf)."""
    credit = credit + kept.astype(jnp.float32) - cfg.rho_floor * cfg.num_tokens
    return jnp.clip(credit, -(2.0**24), 2.0**24).astype(jnp.float32)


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
    # Non-finite tokens: never merged, replaced in the output, counted (`_nonfinite_fill`).
    tokens = tuple(frame.tokens)
    bad, num_bad, fill = _nonfinite_fill(tokens)
    state, signals = _primary_signals(cfg, state, frame, tokens[index], bad[index])
    excluded = signals.excluded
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
    # The carried topology keeps excluded patches in their groups (`sanitize.rejoin`); this
    # frame's output takes them out.
    primary = split_out(state.assignment, excluded)[0]
    aux, wanted = {}, None
    if cfg.holds_rho_floor:
        wanted = aux_allowance(cfg, state.token_credit, _kept_without_aux(cfg, primary))
    if cfg.use_auxiliary:
        aux, state = _aux_views(cfg, state, frame, bad, aux_mode, wanted)
    assignments = []
    for position, spec in enumerate(cfg.views):
        if position == index:
            assignments.append(primary)
        else:
            assignments.append(aux.get(position, jnp.arange(spec.num_patches, dtype=jnp.int32)))
    # The wrist in Full-View is scattered like any view: passing it through under a
    # `branch.cond` (`reduce_views`' identity path) measured no faster here (docs/step-cost.md).
    reduced = reduce_views(tokens, tuple(assignments), num_nonfinite=num_bad)
    reduced = _replace_nonfinite(reduced, bad, fill)
    if cfg.holds_rho_floor:
        state = state.replace(token_credit=_credit(cfg, state.token_credit, reduced.num_tokens))
    state = state.replace(
        aux_mode=aux_mode,
        aux_gripper=aux_gripper,
        frame=_bump(state.frame),
        nonfinite_count=_bump(state.nonfinite_count, num_bad),
    )
    return reduced, state
