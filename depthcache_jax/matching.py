"""Bipartite soft matching inside regions, on a carried topology (Sec. III-B3).

The topology is an ``assignment`` array: for every patch, the index of the *representative* patch
of the output token it belongs to. A representative always maps to itself, so ``assignment == arange``
marks the output tokens. Every output token is recomputed from the current frame as the
size-weighted mean of its member patches (each patch has size 1, so this is the plain mean of the
members, which is exactly ToMe's size-weighted average of merged tokens).

One round of ToMe-style bipartite soft matching, restricted to each region:
  1. the region's current tokens, in raster order of their representatives, alternate into
     sources A (even rank) and destinations B (odd rank);
  2. every source gets its most cosine-similar destination *in the same region*;
  3. per region, the ``n_k`` sources with the highest similarity merge into their destinations
     (several sources may share a destination; destinations never move in that round).
One round removes at most ⌈|R_k|/2⌉ tokens of a region; further rounds work on the merged tokens.
Reference: Bolya et al., "Token Merging: Your ViT but Faster", ICLR 2023 (bipartite soft matching).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax import branch
from depthcache_jax.segments import segment_count

_NORM_EPS = 1e-6


def _group_sizes(assignment: Int[Array, " P"]) -> Int[Array, " P"]:
    """Members per slot: one small scatter-add on the CPU (the one-hot ``[P, P]`` count costs a
    compare and two reductions there), the one-hot count elsewhere (no scatter kernel to launch).
    Integer counts: the same on every platform."""
    num = assignment.shape[0]
    ones = lambda ids: jax.ops.segment_sum(jnp.ones_like(ids), ids, num).astype(jnp.int32)
    return jax.lax.platform_dependent(
        assignment, cpu=ones, default=lambda ids: segment_count(ids, num)
    )


def group_tokens(
    tokens: Float[Array, "P D"], assignment: Int[Array, " P"]
) -> tuple[Float[Array, "P D"], Int[Array, " P"]]:
    """Slot-indexed output tokens: the mean of each group's current patch tokens.

    Returns:
      ``(means [P, D] float32, sizes [P] int32)``; slot ``i`` holds the token whose representative
      is patch ``i`` (zeros and size 0 for non-representatives).
    """
    num = tokens.shape[0]
    sums = jax.ops.segment_sum(tokens.astype(jnp.float32), assignment, num)
    sizes = _group_sizes(assignment)
    means = sums / jnp.maximum(sizes, 1)[:, None].astype(jnp.float32)
    return means, sizes


def _rank_in_region(member: Bool[Array, " P"], region: Int[Array, " P"], num_slots: int):
    """Rank (0-based, raster order) of each member within its region."""
    onehot = (region[:, None] == jnp.arange(num_slots)[None, :]) & member[:, None]
    running = jnp.cumsum(onehot.astype(jnp.int32), axis=0) - 1
    return jnp.take_along_axis(running, jnp.clip(region, 0, num_slots - 1)[:, None], axis=1)[:, 0]


def _first_max(scores: Float[Array, "A B"], best: Float[Array, " A"]) -> Int[Array, " A"]:
    """``scores.argmax(axis=1)`` given ``best = scores.max(axis=1)``: the first index of each row's
    maximum, or of its first NaN when it has one (as `jnp.argmax`; ``-0.0`` ties ``+0.0``).

    XLA:CPU runs an argmax as a variadic (value, index) reduction that does not vectorise; an
    equality test against the row maximum and one integer min-reduction do, at the same result.
    A NaN is keyed below every maximum, so it wins wherever there is one, whatever ``best`` is
    there (XLA:CPU's vectorised max does not always propagate NaN).
    """
    width = scores.shape[1]
    index = jnp.arange(width, dtype=jnp.int32)
    key = jnp.where(
        jnp.isnan(scores), index, jnp.where(scores == best[:, None], index + width, 2 * width)
    )
    first = jnp.min(key, axis=1)
    return jnp.where(first < width, first, first - width)


def bipartite_round(
    group: Float[Array, "P D"],
    is_token: Bool[Array, " P"],
    region: Int[Array, " P"],
    num_merges: Int[Array, " S"],
) -> tuple[Int[Array, " P"], Int[Array, " S"]]:
    """One round of region-restricted bipartite soft matching.

    Args:
      group: ``[P, D]`` slot-indexed current tokens (see `group_tokens`).
      is_token: ``[P]`` which slots are output tokens (representatives).
      region: ``[P]`` region slot of each representative; negative = excluded (protected).
      num_merges: ``[S]`` merges wanted per region in this round (clipped to what is possible).

    Returns:
      ``(destination [P], merged [S])``: for every slot, the slot it merges into (itself if it stays;
      apply as ``destination[assignment]``), and the merges made per region.
    """
    num, _ = group.shape
    num_slots = num_merges.shape[0]
    member = is_token & (region >= 0) & (region < num_slots)
    rank = _rank_in_region(member, region, num_slots)
    is_source = member & (rank % 2 == 0)
    is_dest = member & (rank % 2 == 1)
    # Fixed capacities: per region ⌈n/2⌉ sources and ⌊n/2⌋ destinations.
    cap_source = num // 2 + num_slots
    cap_dest = num // 2
    source_idx = jnp.nonzero(is_source, size=cap_source, fill_value=num)[0]
    dest_idx = jnp.nonzero(is_dest, size=cap_dest, fill_value=num)[0]

    norm = jnp.linalg.norm(group, axis=-1, keepdims=True)
    unit = group / jnp.maximum(norm, _NORM_EPS)
    unit = jnp.concatenate([unit, jnp.zeros((1, unit.shape[1]), unit.dtype)])
    padded_region = jnp.concatenate(
        [jnp.where(member, region, -1), jnp.full((1,), -1, region.dtype)]
    )
    source_region = padded_region[source_idx]
    dest_region = jnp.where(padded_region[dest_idx] >= 0, padded_region[dest_idx], -2)

    scores = jnp.dot(unit[source_idx], unit[dest_idx].T, precision=jax.lax.Precision.HIGHEST)
    same = (source_region[:, None] == dest_region[None, :]) & (source_region >= 0)[:, None]
    scores = jnp.where(same, scores, -jnp.inf)
    best = scores.max(axis=1)
    partner = _first_max(scores, best)
    eligible = jnp.isfinite(best)

    # Per region, the highest-similarity sources first: sort by (region, -similarity).
    key = jnp.where(eligible, source_region.astype(jnp.float32) * 4.0 - best, jnp.inf)
    order = jnp.argsort(key, stable=True)
    safe_region = jnp.where(eligible, source_region, num_slots)
    counts = segment_count(safe_region, num_slots + 1, eligible)
    start = jnp.cumsum(counts) - counts
    sorted_region = safe_region[order]
    rank_sorted = jnp.arange(cap_source) - start[sorted_region]
    wanted = jnp.concatenate([jnp.maximum(num_merges, 0), jnp.zeros((1,), num_merges.dtype)])
    chosen_sorted = eligible[order] & (rank_sorted < wanted[sorted_region])
    chosen = jnp.zeros((cap_source,), bool).at[order].set(chosen_sorted)

    merged = segment_count(safe_region, num_slots, chosen)
    target = jnp.where(chosen, dest_idx[partner], source_idx)
    destination = jnp.arange(num + 1).at[source_idx].set(target)[:num]
    return destination.astype(jnp.int32), merged


def merge_rounds(
    tokens: Float[Array, "P D"],
    assignment: Int[Array, " P"],
    region: Int[Array, " P"],
    num_merges: Int[Array, " S"],
    rounds: int,
) -> tuple[Int[Array, " P"], Int[Array, " S"]]:
    """Adds up to ``num_merges[k]`` merges to each region's topology, over ``rounds`` rounds.

    Each round re-groups the current tokens under the updated topology before matching, so chained
    merges stay exact size-weighted averages. If the rounds cannot reach the requested count (a
    region too small, or more than its rounds allow), the shortfall is returned via ``merged`` and
    the caller's schedule asks again next frame.

    A round runs only while some region still wants a merge (a `branch.cond` on a traced
    predicate: skipped on the CPU at batch 1, selected elsewhere). This is exact: with nothing
    wanted, `bipartite_round` chooses no source, so its destination is the identity and the
    topology comes back unchanged. A steady frame (nothing scheduled) therefore matches nothing.

    Returns:
      ``(assignment [P], merged [S])``: the new topology and the merges actually made.
    """
    num = tokens.shape[0]

    def one_round(operands):
        assignment, total = operands
        group, _ = group_tokens(tokens, assignment)
        is_token = assignment == jnp.arange(num)
        destination, merged = bipartite_round(group, is_token, region, num_merges - total)
        return destination[assignment].astype(assignment.dtype), (total + merged).astype(
            total.dtype
        )

    operands = (assignment, jnp.zeros_like(num_merges))
    for _ in range(rounds):
        wanted = (num_merges - operands[1] > 0).any()
        operands = branch.cond(wanted, one_round, lambda operands: operands, operands)
    return operands


def reduce_views(
    tokens: tuple[Float[Array, "N_v D"], ...],
    assignments: tuple[Int[Array, " N_v"], ...],
    num_nonfinite: Int[Array, ""] | int = 0,
    identity: tuple[bool | Bool[Array, ""], ...] | None = None,
):
    """Builds a `Reduced` over all views from each view's tokens and (view-local) topology.

    Slot ``offset_v + i`` holds view v's token represented by its patch ``i``. Output tokens keep
    the input dtype (means are computed in float32). ``num_nonfinite`` is the count of non-finite
    input tokens the caller replaced (`depthcache_jax.sanitize`), reported as
    `Reduced.num_nonfinite`.

    ``identity``, per view: ``True`` when its assignment is the identity by construction, or a
    traced bool scalar saying so on this frame (the wrist in Full-View). Such a view skips the
    scatter: its sums are its tokens with ``-0.0`` as ``+0.0`` (what adding them to zeros gives)
    and its sizes ones, bit for bit the same `Reduced`. A traced predicate picks the
    path with `branch.cond` (on the CPU at batch 1 only the live one runs).
    """
    from depthcache_jax.types import Reduced  # local: types imports nothing from here

    dtype = jnp.result_type(*[t.dtype for t in tokens])
    total = sum(view_tokens.shape[0] for view_tokens in tokens)
    identity = (False,) * len(tokens) if identity is None else identity
    # One buffer for every view, each view's members scatter-added into its own slots in patch
    # order: the same sums as a segment sum per view (`group_tokens`), bit for bit, without a
    # zero buffer per view (XLA copies a shared one) or a concatenation pass.
    sums = jnp.zeros((total, tokens[0].shape[1]), jnp.float32)
    sizes, globals_ = [], []
    offset = 0
    for view_tokens, assignment, same in zip(tokens, assignments, identity, strict=True):
        ids = assignment + offset
        values = view_tokens.astype(jnp.float32)

        def scatter(sums, ids=ids, values=values, assignment=assignment):
            return sums.at[ids].add(values, mode="drop"), _group_sizes(assignment)

        def passthrough(sums, offset=offset, values=values):
            # 0.0 + x, as the scatter adds it: -0.0 becomes +0.0 (a select XLA cannot fold away).
            plus_zero = jnp.where(values == 0.0, 0.0, values)
            sums = jax.lax.dynamic_update_slice(sums, plus_zero, (offset, 0))
            return sums, jnp.ones((values.shape[0],), jnp.int32)

        if same is True:
            sums, view_sizes = passthrough(sums)
        elif same is False:
            sums, view_sizes = scatter(sums)
        else:
            sums, view_sizes = branch.cond(same, passthrough, scatter, sums)
        sizes.append(view_sizes)
        globals_.append(ids)
        offset += view_tokens.shape[0]
    sizes = jnp.concatenate(sizes)
    mask = sizes > 0
    # A slot that represents no token holds +0.0 (an empty sum divided by 1): zero, bit for bit.
    out = (sums / jnp.maximum(sizes, 1)[:, None].astype(jnp.float32)).astype(dtype)
    return Reduced(
        tokens=out,
        mask=mask,
        positions=jnp.arange(offset, dtype=jnp.int32),
        sizes=sizes.astype(jnp.int32),
        num_tokens=mask.sum().astype(jnp.int32),
        assignment=jnp.concatenate(globals_).astype(jnp.int32),
        num_nonfinite=jnp.asarray(num_nonfinite, jnp.int32),
    )
