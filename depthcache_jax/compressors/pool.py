"""2×2 spatial pooling: average 2×2 patch blocks, as many blocks as it takes to reach ρ.

Each pooled block turns 4 tokens into one (removes 3), so view v pools
``b_v = min(B_v, ⌊(N_v − ⌈ρ·N_v⌉)/3⌋)`` of its ``B_v = ⌊rows/2⌋·⌊cols/2⌋`` blocks and keeps
``N_v − 3·b_v`` tokens: never fewer than ``⌈ρ·N_v⌉`` and at most 2 more. At ρ = 0.25 on a 16×16
view every block is pooled: 64 tokens of size 4 (plain 2×2 average pooling). With an odd grid the
last row/column is never pooled, which bounds the reachable ρ from below.

Which blocks (``block_order``):
  * ``"variance"`` (default): the ``b_v`` blocks whose four tokens vary least this frame (mean squared
    distance to the block mean), i.e. pooling where it loses least — a content-aware but purely
    spatial baseline, recomputed every frame;
  * ``"spread"``: a fixed pattern, blocks ``⌊i·B_v/b_v⌋`` for ``i < b_v`` in raster order.
A pooled block's token sits in the slot of its top-left patch (merge kind: sizes 4, and the valid
sizes of a view still sum to its patch count).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax.compressors.common import (
    CounterState,
    bump,
    check_compressor_state,
    check_retention,
    check_views,
    check_views_frame,
    init_counter,
    kept_count,
)
from depthcache_jax.config import ViewSpec, check_choice, pi05_views, set_fields
from depthcache_jax.matching import reduce_views
from depthcache_jax.sanitize import sanitize_views
from depthcache_jax.types import Frame, Reduced


def block_members(grid: tuple[int, int]) -> np.ndarray:
    """``[B, 4]`` raster indices of each 2×2 block (top-left first), blocks in raster order."""
    rows, cols = grid
    top, left = np.meshgrid(np.arange(rows // 2) * 2, np.arange(cols // 2) * 2, indexing="ij")
    corner = (top * cols + left).reshape(-1)
    return np.stack([corner, corner + 1, corner + cols, corner + cols + 1], axis=1).astype(np.int32)


def pooled_blocks(num_patches: int, num_blocks: int, retention: float) -> int:
    """How many blocks to pool: ``min(B, ⌊(N − ⌈ρ·N⌉)/3⌋)``."""
    return min(num_blocks, (num_patches - kept_count(num_patches, retention)) // 3)


@dataclasses.dataclass(frozen=True)
class PoolConfig:
    """Static config of 2×2 pooling.

    Attributes:
      views: camera views in model order (default pi0.5's base + wrist).
      retention [ρ]: target share of each view's tokens (see the module docstring for the count).
      block_order: ``"variance"`` (lowest intra-block variance first) or ``"spread"`` (fixed).
    """

    views: tuple[ViewSpec, ...] = dataclasses.field(default_factory=pi05_views)
    retention: float = 0.6
    block_order: Literal["variance", "spread"] = "variance"

    def __post_init__(self):
        set_fields(self, views=check_views("PoolConfig", self.views))
        set_fields(self, retention=check_retention("PoolConfig", self.retention))
        check_choice("PoolConfig", "block_order", self.block_order, ("variance", "spread"))

    def blocks_per_view(self) -> tuple[int, ...]:
        """2×2 blocks each view pools, ``b_v``."""
        return tuple(
            pooled_blocks(v.num_patches, block_members(v.grid).shape[0], self.retention)
            for v in self.views
        )


def init(config: PoolConfig) -> CounterState:
    """Nothing is carried across frames except a frame counter (blocks are chosen per frame)."""
    del config
    return init_counter()


def view_assignment(
    config: PoolConfig,
    view: ViewSpec,
    tokens: Float[Array, "N_v D"],
    count: int,
    excluded: Bool[Array, " N_v"] | None = None,
) -> Int[Array, " N_v"]:
    """View-local topology: the patches of the chosen blocks map to the block's top-left patch.

    A block with an ``excluded`` patch (a non-finite token, `depthcache_jax.sanitize`) is never
    pooled; with ``"variance"`` order the next-best block is pooled instead.
    """
    identity = jnp.arange(view.num_patches, dtype=jnp.int32)
    members = block_members(view.grid)
    if count == 0:
        return identity
    blocked = (
        jnp.zeros(members.shape[0], bool) if excluded is None else excluded[members].any(axis=1)
    )
    if config.block_order == "spread":
        chosen = np.zeros(members.shape[0], bool)
        chosen[(np.arange(count) * members.shape[0]) // count] = True
        chosen = jnp.asarray(chosen) & ~blocked
    else:
        block = tokens.astype(jnp.float32)[members]  # [B, 4, D]
        spread = jnp.sum((block - block.mean(axis=1, keepdims=True)) ** 2, axis=(1, 2)) / 4.0
        spread = jnp.where(blocked, jnp.inf, jnp.nan_to_num(spread, nan=jnp.inf))
        rank = jnp.argsort(jnp.argsort(spread, stable=True), stable=True)
        chosen = (rank < count) & ~blocked
    target = jnp.where(chosen[:, None], members[:, :1], members)
    return identity.at[members.reshape(-1)].set(target.reshape(-1).astype(jnp.int32))


def step(config: PoolConfig, state: CounterState, frame: Frame) -> tuple[Reduced, CounterState]:
    """Average-pool the chosen 2×2 blocks of every view; other patches pass unchanged."""
    check_views_frame(config.views, frame)
    check_compressor_state(init, config, state)
    tokens, bad, num_bad = sanitize_views(tuple(frame.tokens))
    assignments = tuple(
        view_assignment(config, view, view_tokens, count, excluded)
        for view, view_tokens, excluded, count in zip(
            config.views, tokens, bad, config.blocks_per_view()
        )
    )
    reduced = reduce_views(tokens, assignments, num_nonfinite=num_bad)
    return reduced, CounterState(frame=bump(state.frame))
