"""Random drop: each frame keeps a uniformly random subset of ``⌈ρ·N_v⌉`` tokens of every view.

The floor of any token-reduction method: no content, no depth, no memory. It is a drop-kind
compressor (see `common.drop_reduced`): the kept tokens pass unchanged, the others are represented
by no token. The PRNG key lives in the state and is split every step, so an episode is reproducible
from ``seed`` and a batch of robots (``vmap`` over states built with different seeds) draws
independent subsets.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from depthcache_jax.compressors.common import (
    bump,
    check_compressor_state,
    check_retention,
    check_views,
    check_views_frame,
    drop_reduced,
    kept_count,
)
from depthcache_jax.config import ViewSpec, check_int, pi05_views, set_fields
from depthcache_jax.sanitize import sanitize_views
from depthcache_jax.types import Frame, Reduced


@dataclasses.dataclass(frozen=True)
class RandomDropConfig:
    """Static config of random drop.

    Attributes:
      views: camera views in model order (default pi0.5's base + wrist).
      retention [ρ]: view v keeps exactly ``⌈ρ·N_v⌉`` tokens every frame (see `kept_count`).
      seed: seed of the PRNG key created by `init`.
    """

    views: tuple[ViewSpec, ...] = dataclasses.field(default_factory=pi05_views)
    retention: float = 0.6
    seed: int = 0

    def __post_init__(self):
        set_fields(self, views=check_views("RandomDropConfig", self.views))
        set_fields(self, retention=check_retention("RandomDropConfig", self.retention))
        set_fields(self, seed=check_int("RandomDropConfig", "seed", self.seed))

    def keep_per_view(self) -> tuple[int, ...]:
        """Tokens each view keeps, ``⌈ρ·N_v⌉``."""
        return tuple(kept_count(v.num_patches, self.retention) for v in self.views)


@struct.dataclass
class RandomDropState:
    """Carried state of random drop.

    Attributes:
      key: ``[2]`` uint32, the raw PRNG key (split every step).
      frame: int32 scalar, frames seen since `init` (saturating).
    """

    key: jax.Array
    frame: jax.Array


def init(
    config: RandomDropConfig, seed: int | jax.Array | None = None, key: jax.Array | None = None
) -> RandomDropState:
    """The key: ``key`` if given (raw ``uint32[2]`` or typed), else ``PRNGKey(seed)``, where ``seed``
    defaults to ``config.seed``. Pass a per-robot/per-episode key or seed under ``vmap``."""
    if key is None:
        key = jax.random.PRNGKey(config.seed if seed is None else seed)
    elif jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return RandomDropState(key=jnp.asarray(key, jnp.uint32), frame=jnp.zeros((), jnp.int32))


def step(
    config: RandomDropConfig, state: RandomDropState, frame: Frame
) -> tuple[Reduced, RandomDropState]:
    """Keep ``⌈ρ·N_v⌉`` uniformly random tokens per view (a fresh subset each frame)."""
    check_views_frame(config.views, frame)
    check_compressor_state(init, config, state)
    key, draw = jax.random.split(state.key)
    keep = []
    for index, (view, count) in enumerate(zip(config.views, config.keep_per_view())):
        # The ranks of i.i.d. uniforms are a uniform random permutation; keep the first `count`.
        noise = jax.random.uniform(jax.random.fold_in(draw, index), (view.num_patches,))
        rank = jnp.argsort(jnp.argsort(noise))
        keep.append(rank < count)
    tokens, _, num_bad = sanitize_views(tuple(frame.tokens))
    reduced = drop_reduced(tokens, tuple(keep), num_nonfinite=num_bad)
    return reduced, RandomDropState(key=key, frame=bump(state.frame))
