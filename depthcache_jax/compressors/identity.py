"""The identity compressor: every patch token passes unchanged (the uncompressed reference, ρ = 1)."""

from __future__ import annotations

import dataclasses

from depthcache_jax.compressors.common import (
    CounterState,
    bump,
    check_compressor_state,
    check_views,
    check_views_frame,
    identity_assignment,
    init_counter,
)
from depthcache_jax.config import ViewSpec, pi05_views, set_fields
from depthcache_jax.matching import reduce_views
from depthcache_jax.sanitize import sanitize_views
from depthcache_jax.types import Frame, Reduced


@dataclasses.dataclass(frozen=True)
class IdentityConfig:
    """Static config of the identity compressor.

    Attributes:
      views: camera views in model order (default pi0.5's base + wrist, 16x16x2048 each).
    """

    views: tuple[ViewSpec, ...] = dataclasses.field(default_factory=pi05_views)

    def __post_init__(self):
        set_fields(self, views=check_views("IdentityConfig", self.views))


def init(config: IdentityConfig) -> CounterState:
    """A frame counter (the only state)."""
    del config
    return init_counter()


def step(config: IdentityConfig, state: CounterState, frame: Frame) -> tuple[Reduced, CounterState]:
    """All N tokens valid, each of size 1, equal to the input token (a non-finite one replaced,
    see `depthcache_jax.sanitize`)."""
    check_views_frame(config.views, frame)
    check_compressor_state(init, config, state)
    tokens, _, num_bad = sanitize_views(tuple(frame.tokens))
    assignments = tuple(identity_assignment(v) for v in config.views)
    identity = (True,) * len(assignments)  # no scatter: every view passes through
    reduced = reduce_views(tokens, assignments, num_nonfinite=num_bad, identity=identity)
    return reduced, CounterState(frame=bump(state.frame))
