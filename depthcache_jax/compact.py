"""From fixed capacity to fewer tokens: `compact` gathers the valid tokens into a static length.

`Reduced` keeps every view at full capacity with a mask, which is what `lax.scan` and `vmap` need.
For the language model to really do less work its input must be *shorter*: `compact` gathers the
valid tokens, in raster order, into one of a few static capacities ("buckets"), so a model compiled
once per bucket runs on fewer tokens. `select_bucket` picks the smallest bucket that holds a count.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax.types import Reduced


def compact(
    reduced: Reduced, capacity: int
) -> tuple[Float[Array, "C D"], Bool[Array, " C"], Int[Array, " C"]]:
    """Gathers the valid tokens of ``reduced`` into ``capacity`` slots, in raster order.

    Args:
      reduced: a compressor's output (``tokens [N, D]``, ``mask [N]``, ``positions``, ``sizes``).
      capacity: static output length (``>= 1``; may exceed N, then the tail is padding).

    Returns:
      ``(tokens [C, D], mask [C], positions [C])``. Valid tokens come first, in increasing position;
      padding slots have ``mask = False``, zero tokens and position of the last valid token (so a
      cumsum-style position rule is unaffected).

    Overflow (more valid tokens than ``capacity``) never drops a token silently: the tokens that do
    not fit are *merged* into the last slot by size-weighted averaging (the same operation the
    compressor uses), so every patch is still represented and all slots are valid. The last slot's
    position is that of its first token. Use `select_bucket` on the host to avoid overflow, and
    `overflow_count` to see how many tokens were folded.

    Example:
      >>> capacity = select_bucket(int(reduced.num_tokens), make_buckets(512))  # doctest: +SKIP
      >>> tokens, mask, positions = compact(reduced, capacity)  # doctest: +SKIP
    """
    if not isinstance(capacity, int | np.integer) or capacity < 1:
        raise ValueError(f"compact: capacity must be a static int >= 1, got {capacity!r}")
    capacity = int(capacity)
    mask = reduced.mask
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1
    slot = jnp.where(mask, jnp.minimum(rank, capacity - 1), capacity)
    weight = jnp.where(mask, jnp.maximum(reduced.sizes, 1), 0).astype(jnp.float32)
    values = reduced.tokens.astype(jnp.float32)
    sums = jax.ops.segment_sum(values * weight[:, None], slot, capacity)
    total = jax.ops.segment_sum(weight, slot, capacity)
    members = jax.ops.segment_sum(mask.astype(jnp.int32), slot, capacity)
    # A slot holding a single token returns it bit-exactly (no multiply-divide rounding).
    single = jax.ops.segment_sum(jnp.where(mask[:, None], values, 0.0), slot, capacity)
    out = jnp.where((members == 1)[:, None], single, sums / jnp.maximum(total, 1e-12)[:, None])
    out_mask = members > 0
    big = jnp.iinfo(jnp.int32).max
    first = jax.ops.segment_min(jnp.where(mask, reduced.positions, big), slot, capacity)
    last_valid = jnp.max(jnp.where(mask, reduced.positions, 0))
    positions = jnp.where(out_mask, first, last_valid).astype(jnp.int32)
    tokens = jnp.where(out_mask[:, None], out, 0.0).astype(reduced.tokens.dtype)
    return tokens, out_mask, positions


def compact_sizes(reduced: Reduced, capacity: int) -> Int[Array, " C"]:
    """``[C]`` the sizes (patches represented) of `compact`'s ``capacity`` slots, in its order.

    A valid token's size goes to its rank among the valid tokens; padding slots get 0. On overflow
    the tokens that `compact` folds into its last slot add their sizes to that slot, so the sizes
    still sum to the patches represented.
    """
    rank = jnp.cumsum(reduced.mask.astype(jnp.int32)) - 1
    slot = jnp.where(reduced.mask, jnp.minimum(rank, capacity - 1), capacity)
    return jnp.zeros((capacity + 1,), jnp.int32).at[slot].add(reduced.sizes)[:capacity]


def overflow_count(reduced: Reduced, capacity: int) -> Int[Array, ""]:
    """How many valid tokens `compact` would fold into its last slot (0 when they fit)."""
    return jnp.maximum(reduced.num_tokens - capacity, 0).astype(jnp.int32)


def select_bucket(num_tokens: int, buckets: Sequence[int]) -> int:
    """The smallest bucket ``>= num_tokens`` (host side; ``num_tokens`` is a Python int).

    Raises:
      ValueError: if no bucket is large enough — the caller must include the full capacity.
    """
    buckets = tuple(buckets)
    if not buckets or not all(isinstance(b, int | np.integer) and b >= 1 for b in buckets):
        raise ValueError(f"select_bucket: buckets must be ints >= 1, got {buckets!r}")
    fitting = [b for b in sorted(buckets) if b >= num_tokens]
    if not fitting:
        raise ValueError(
            f"select_bucket: {num_tokens} valid tokens exceed the largest bucket {max(buckets)}; "
            "add a bucket equal to the full token count"
        )
    return fitting[0]


def make_buckets(
    total: int, sizes: Sequence[float] = (0.5, 0.625, 0.75, 0.875, 1.0)
) -> tuple[int, ...]:
    """Static capacities as fractions of ``total`` (rounded up to a multiple of 8), always incl. total."""
    if not isinstance(total, int | np.integer) or total < 1:
        raise ValueError(f"make_buckets: total must be an int >= 1, got {total!r}")
    if not sizes or not all(0.0 < float(f) <= 1.0 for f in sizes):
        raise ValueError(f"make_buckets: sizes must be fractions in (0, 1], got {tuple(sizes)}")
    buckets = {min(total, int(-(-int(np.ceil(f * total)) // 8) * 8)) for f in sizes}
    buckets.add(total)
    return tuple(sorted(buckets))
