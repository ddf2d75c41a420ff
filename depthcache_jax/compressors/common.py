"""Pieces every baseline compressor shares: the ρ → count rule, frame checks, drop-style outputs.

Retention ρ is the fraction of a view's N_v patch tokens that reach the language model. Every
baseline maps it to a count with the *same* rule, `kept_count`, so that two baselines configured
with one ρ keep the same number of tokens and comparisons are at matched ρ.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax.config import ViewSpec, check_float
from depthcache_jax.types import Frame, Reduced, check_frame, check_state

# Compressor kinds (`Compressor.kind`): which invariants of `Reduced` hold.
MERGE = "merge"  # every patch is represented: valid sizes of a view sum to its patch count
DROP = "drop"  # some patches are represented by no token (assignment -1); kept tokens have size 1
MODEL = "model"  # pre-LLM output is the identity; the reduction happens inside the model (FastV)
KINDS = (MERGE, DROP, MODEL)

# Assignment of a dropped patch in a drop-kind `Reduced`: no output token stands for it.
DROPPED = -1

_COUNTER_MAX = 2**31 - 2


def kept_count(num_patches: int, retention: float) -> int:
    """Tokens kept out of ``num_patches`` at retention ρ: ``⌈ρ·N⌉``, clipped to ``[1, N]``.

    Rounding up (with a 1e-9 guard so exact products such as 0.25·256 = 64 stay exact) means a
    baseline never keeps *fewer* than the nominal share. pi0.5 at ρ = 0.6: ⌈0.6·256⌉ = 154 per view,
    308 of 512 over the two cameras.

    >>> kept_count(256, 0.6), kept_count(256, 0.25), kept_count(16, 0.6)
    (154, 64, 10)
    """
    if not 0.0 < retention <= 1.0:
        raise ValueError(f"retention must be in (0, 1], got {retention}")
    return min(num_patches, max(1, math.ceil(retention * num_patches - 1e-9)))


def check_views(owner: str, views: tuple[ViewSpec, ...]) -> tuple[ViewSpec, ...]:
    """Static validation of a baseline config's ``views`` (raises naming ``owner``); returns them
    as a tuple (a list is accepted and converted, so the config stays hashable)."""
    if isinstance(views, list):
        views = tuple(views)
    if not isinstance(views, tuple) or not views or not all(isinstance(v, ViewSpec) for v in views):
        raise ValueError(f"{owner}.views: expected a non-empty tuple of ViewSpec, got {views!r}")
    if len({v.name for v in views}) != len(views):
        raise ValueError(f"{owner}.views: view names must be unique")
    if len({v.token_dim for v in views}) != 1:
        raise ValueError(f"{owner}.views: all views need one token_dim")
    return views


def check_retention(owner: str, retention: float) -> float:
    """Static validation of a retention ρ ∈ (0, 1] (raises naming ``owner``); returns a float."""
    return check_float(owner, "retention", retention, 0.0, 1.0, low_open=True)


@dataclasses.dataclass(frozen=True)
class _FrameSpec:
    """What `types.check_frame` reads from a config: ``views`` and ``num_tokens``.

    Baselines do not carry a `DepthCacheConfig` (they need no depth, protection or action layout),
    so they check frames through this adapter; ``action_dim=0`` accepts any 2-D action chunk.
    """

    views: tuple[ViewSpec, ...]

    @property
    def num_tokens(self) -> int:
        return sum(v.num_patches for v in self.views)


def check_views_frame(views: tuple[ViewSpec, ...], frame: Frame) -> None:
    """Trace-time check of ``frame`` against ``views`` (same errors as `types.check_frame`)."""
    check_frame(_FrameSpec(views), frame, action_dim=0)


@functools.cache
def _state_spec(init_fn: Callable[[Any], Any], config: Any) -> Any:
    return jax.eval_shape(functools.partial(init_fn, config))


def check_compressor_state(init_fn: Callable[[Any], Any], config: Any, state: Any) -> None:
    """Trace-time check of ``state`` against ``init_fn(config)``'s tree, shapes and dtypes
    (`types.check_state`): a state of another compressor, config or batch size fails naming the
    field."""
    check_state(_state_spec(init_fn, config), state)


def bump(counter: Int[Array, ""]) -> Int[Array, ""]:
    """Saturating frame counter increment."""
    return jnp.minimum(counter + 1, _COUNTER_MAX).astype(jnp.int32)


@struct.dataclass
class CounterState:
    """State of a stateless compressor: only the number of frames seen (saturating).

    Attributes:
      frame: int32 scalar, frames seen since `init`.
    """

    frame: jax.Array


def init_counter() -> CounterState:
    """A `CounterState` at frame 0."""
    return CounterState(frame=jnp.zeros((), jnp.int32))


def identity_assignment(view: ViewSpec) -> Int[Array, " N_v"]:
    """The view-local identity topology: every patch is its own token."""
    return jnp.arange(view.num_patches, dtype=jnp.int32)


def drop_reduced(
    tokens: tuple[Float[Array, "N_v D"], ...],
    keep: tuple[Bool[Array, " N_v"], ...],
    num_nonfinite: Int[Array, ""] | int = 0,
) -> Reduced:
    """A drop-kind `Reduced`: kept patches pass unchanged, dropped patches vanish.

    The representation of a drop (the `Reduced` contract is written for merges):
      * a kept patch ``i`` is its own token: ``mask[i]``, ``sizes[i] = 1``, ``assignment[i] = i``;
      * a dropped patch has ``mask = False``, ``sizes = 0``, zero token and ``assignment = -1``
        (`DROPPED`): no output token stands for it, so the valid sizes of a view sum to the number
        of *kept* patches, not to its patch count.
    `compact` reads only ``mask``, ``tokens``, ``positions`` and ``sizes`` and so treats drops
    correctly; code that gathers with ``assignment`` must mask ``assignment < 0`` first.
    """
    dtype = jnp.result_type(*[t.dtype for t in tokens])
    mask = jnp.concatenate(keep)
    values = jnp.concatenate([t.astype(dtype) for t in tokens])
    num = mask.shape[0]
    slots = jnp.arange(num, dtype=jnp.int32)
    return Reduced(
        tokens=jnp.where(mask[:, None], values, jnp.zeros((), dtype)),
        mask=mask,
        positions=slots,
        sizes=mask.astype(jnp.int32),
        num_tokens=mask.sum().astype(jnp.int32),
        assignment=jnp.where(mask, slots, DROPPED).astype(jnp.int32),
        num_nonfinite=jnp.asarray(num_nonfinite, jnp.int32),
    )
