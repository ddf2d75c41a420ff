"""FastV (Chen et al., ECCV 2024): prune image tokens *inside* the language model, once, at layer K.

FastV runs the first K layers (K = 2) on every token, ranks the image tokens by the attention they
receive at layer K, keeps the top ``(1 − R)·N`` and drops the rest from the sequence for all later
layers; kept tokens keep their original RoPE positions. It cannot act before the LLM, so as a
compressor it is of kind ``"model"``:

  * `step` passes every token through (the identity `Reduced`, all N valid);
  * the config carries the static prune settings, `FastVConfig.prune_layer` (K) and
    `FastVConfig.keep_for` (how many image tokens survive), which the rollout hands to the model's
    prune hook; `keep_mask` is the reference selection rule (exact top-k by received attention).

Retention ρ = 1 − R counts over all image tokens of the model call together (FastV ranks them
jointly, not per camera): ``keep_for(N) = ⌈ρ·N⌉`` (see `common.kept_count`); pi0.5 at ρ = 0.6
keeps 308 of 512.

The model side is `depthcache_jax.models.FastVPrune` (build it with `FastVConfig.model_prune`):
layers ``0 .. K−1`` see every token, the image tokens are ranked by the attention they received in
layer K−1 (the last full layer, as FastV's code does), averaged over heads and the valid text
queries (the paper averages over all queries, the code uses the last query; the model's choice is
the statistic DepthCache also reads), and layers ``K ..`` run on the kept ones only.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from depthcache_jax.compressors import identity
from depthcache_jax.compressors.common import (
    CounterState,
    check_retention,
    check_views,
    kept_count,
)
from depthcache_jax.config import ViewSpec, check_int, pi05_views, set_fields
from depthcache_jax.types import Frame, Reduced


@dataclasses.dataclass(frozen=True)
class FastVConfig:
    """Static config of FastV.

    Attributes:
      views: camera views in model order (default pi0.5's base + wrist).
      retention [ρ = 1 − R]: share of the image tokens kept after layer K (default 0.6; FastV's own
        default R = 50% is ``retention=0.5``).
      prune_layer [K]: the LLM layer whose attention ranks the image tokens; layers ``>= K`` run on
        the kept tokens only. FastV's default K = 2.
    """

    views: tuple[ViewSpec, ...] = dataclasses.field(default_factory=pi05_views)
    retention: float = 0.6
    prune_layer: int = 2

    def __post_init__(self):
        set_fields(self, views=check_views("FastVConfig", self.views))
        set_fields(self, retention=check_retention("FastVConfig", self.retention))
        set_fields(self, prune_layer=check_int("FastVConfig", "prune_layer", self.prune_layer, 1))

    @property
    def num_image_tokens(self) -> int:
        """N: the image tokens of this layout, all views together."""
        return sum(v.num_patches for v in self.views)

    def keep_for(self, num_image_tokens: int) -> int:
        """Image tokens kept after layer K out of ``num_image_tokens``: ``⌈ρ·N⌉``."""
        return kept_count(num_image_tokens, self.retention)

    @property
    def keep(self) -> int:
        """`keep_for` of this layout's N (308 for pi0.5 at ρ = 0.6)."""
        return self.keep_for(self.num_image_tokens)

    def model_prune(self, num_image_tokens: int | None = None):
        """The model's static prune hook, ``models.FastVPrune(layer=K, keep=keep_for(N))``.

        ``num_image_tokens`` defaults to this layout's N; pass the model call's ``T_img`` when it
        differs (e.g. openpi's fixed three-camera layout with a masked camera).
        """
        from depthcache_jax.models import FastVPrune  # local: compressors need no model otherwise

        count = self.num_image_tokens if num_image_tokens is None else num_image_tokens
        return FastVPrune(layer=self.prune_layer, keep=self.keep_for(count))


def fit_prune_layer(config: FastVConfig, depth: int) -> tuple[FastVConfig, str | None]:
    """``config`` with K clipped to a ``depth``-layer language model, and a note when it changed.

    FastV needs ``1 <= K < depth`` (at least one layer after the cut). FastV's K = 2 does not exist
    in a 2-layer model (the tiny CPU config): there the last layer that still leaves a pruned layer,
    ``depth − 1``, is used.

    >>> fit_prune_layer(FastVConfig(), 2)[0].prune_layer
    1

    Raises:
      ValueError: if ``depth < 2`` (no layer is left to prune in).
    """
    if depth < 2:
        raise ValueError(f"FastV needs a language model of >= 2 layers to prune in, got {depth}")
    if config.prune_layer < depth:
        return config, None
    layer = depth - 1
    note = (
        f"FastV prune_layer {config.prune_layer} does not exist in a {depth}-layer language "
        f"model: pruning after layer {layer} instead"
    )
    return dataclasses.replace(config, prune_layer=layer), note


def keep_mask(scores: Float[Array, " N"], keep: int) -> Bool[Array, " N"]:
    """FastV's selection: the ``keep`` image tokens with the highest received attention.

    Ties break towards the lower index (`jax.lax.top_k`). Non-finite scores rank last.
    """
    scores = jnp.nan_to_num(scores.astype(jnp.float32), nan=-jnp.inf, posinf=-jnp.inf)
    _, index = jax.lax.top_k(scores, keep)
    return jnp.zeros(scores.shape, bool).at[index].set(True)


def init(config: FastVConfig) -> CounterState:
    """A frame counter: FastV keeps no memory across model calls."""
    return identity.init(config)


def step(config: FastVConfig, state: CounterState, frame: Frame) -> tuple[Reduced, CounterState]:
    """The identity before the LLM (`identity.step`); the pruning is the model's, driven by
    `prune_layer`/`keep`."""
    return identity.step(config, state, frame)
