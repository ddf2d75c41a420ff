"""ToMe-uniform: per-frame bipartite soft matching at one uniform ratio over each whole view.

The paper's "transplanted token merging" baseline: ToMe (Bolya et al., ICLR 2023) applied to the
vision tokens before the language model, with no depth partition, no protection and no temporal
topology. Every frame starts from the identity topology; each view v is one region and loses
``N_v − kept_count(N_v, ρ)`` tokens (``⌈ρ·N_v⌉`` survive; the same ratio for every view) through
rounds of `matching.merge_rounds` on the cosine similarity of the current tokens (ToMe's metric is
the head-averaged keys; before the LLM the tokens themselves are the natural metric).

Differences from ToMe's reference semantics (``shared/reference/peers.md``), all forced by working on
a slot-indexed, raster-ordered topology:
  * within a round the split is alternate in raster order of the current tokens' representatives
    (ToMe's first round is identical; ToMe re-orders tokens after a merge as [unmerged A, B]);
  * a round may merge all ⌈T/2⌉ sources (ToMe caps r at ⌊T/2⌋; equal for even T);
  * no proportional attention here: sizes are returned in `Reduced.sizes` for a model that wants it.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax.compressors.common import (
    CounterState,
    bump,
    check_compressor_state,
    check_retention,
    check_views,
    check_views_frame,
    identity_assignment,
    init_counter,
    kept_count,
)
from depthcache_jax.config import ViewSpec, pi05_views, set_fields
from depthcache_jax.matching import merge_rounds, reduce_views
from depthcache_jax.sanitize import sanitize_views
from depthcache_jax.types import Frame, Reduced


def rounds_needed(num_patches: int, keep: int) -> int:
    """Bipartite rounds to go from ``num_patches`` to ``keep`` tokens (a round leaves ⌊T/2⌋ at best).

    >>> rounds_needed(256, 154), rounds_needed(256, 64), rounds_needed(256, 256)
    (1, 2, 0)
    """
    rounds, remaining = 0, num_patches
    while remaining > keep:
        remaining //= 2
        rounds += 1
    return rounds


@dataclasses.dataclass(frozen=True)
class ToMeUniformConfig:
    """Static config of ToMe-uniform.

    Attributes:
      views: camera views in model order (default pi0.5's base + wrist).
      retention [ρ]: share of each view's tokens kept; view v keeps ``⌈ρ·N_v⌉`` (see `kept_count`),
        i.e. merge ratio 1 − ρ. Default 0.6, the middle of DepthCache's ρ ≈ 0.59–0.68.
    """

    views: tuple[ViewSpec, ...] = dataclasses.field(default_factory=pi05_views)
    retention: float = 0.6

    def __post_init__(self):
        set_fields(self, views=check_views("ToMeUniformConfig", self.views))
        set_fields(self, retention=check_retention("ToMeUniformConfig", self.retention))

    def keep_per_view(self) -> tuple[int, ...]:
        """Tokens each view keeps, ``⌈ρ·N_v⌉``."""
        return tuple(kept_count(v.num_patches, self.retention) for v in self.views)


def init(config: ToMeUniformConfig) -> CounterState:
    """Nothing is carried across frames except a frame counter."""
    del config
    return init_counter()


def view_assignment(
    tokens: Float[Array, "N_v D"], keep: int, excluded: Bool[Array, " N_v"] | None = None
) -> Int[Array, " N_v"]:
    """The view-local topology after merging ``tokens [N_v, D]`` down to ``keep`` tokens.

    ``excluded`` patches (non-finite tokens, `depthcache_jax.sanitize`) are never merged; the view
    then keeps more than ``keep`` when the others cannot make up the merges.
    """
    num = tokens.shape[0]
    rounds = rounds_needed(num, keep)
    identity = jnp.arange(num, dtype=jnp.int32)
    if rounds == 0:
        return identity
    region = jnp.zeros((num,), jnp.int32)
    if excluded is not None:
        region = jnp.where(excluded, -1, region)
    wanted = jnp.full((1,), num - keep, jnp.int32)
    assignment, _ = merge_rounds(tokens, identity, region, wanted, rounds)
    return assignment


def step(
    config: ToMeUniformConfig, state: CounterState, frame: Frame
) -> tuple[Reduced, CounterState]:
    """Merge every view to ``⌈ρ·N_v⌉`` tokens by bipartite soft matching, from scratch each frame."""
    check_views_frame(config.views, frame)
    check_compressor_state(init, config, state)
    tokens, bad, num_bad = sanitize_views(tuple(frame.tokens))
    assignments = tuple(
        view_assignment(view_tokens, keep, excluded)
        if keep < view.num_patches
        else identity_assignment(view)
        for view, view_tokens, excluded, keep in zip(
            config.views, tokens, bad, config.keep_per_view()
        )
    )
    reduced = reduce_views(tokens, assignments, num_nonfinite=num_bad)
    return reduced, CounterState(frame=bump(state.frame))
