"""The auxiliary (wrist) view's two-state machine and its reduction (Sec. III-C).

The wrist camera moves with the hand, so a cached topology is meaningless there. Instead the
machine reads the last predicted action chunk (all H_a steps, so it switches *before* the motion):

* **Merge** when the gripper command is stable over the chunk and end-effector motion is large
  (transit / transport): the wrist view is reduced by a uniform bipartite merge, recomputed every
  frame, at ``aux_merge_ratio``. [gap] The paper does not give this reduction.
* **Full-View** when the gripper opens or closes within the chunk while motion is small (grasp /
  release): every wrist token passes. [gap] "Within the chunk" includes the command in force when
  the chunk starts (the previous chunk's first command, carried in the state): chunked policies
  switch the gripper between chunks, so a chunk alone is often constant.
* otherwise the state is kept (hysteresis between ``aux_motion_low`` and ``aux_motion_high``).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from depthcache_jax import branch
from depthcache_jax.config import DepthCacheConfig
from depthcache_jax.matching import merge_rounds
from depthcache_jax.protection import attention_protection
from depthcache_jax.types import AUX_FULL, AUX_MERGE


def chunk_signals(
    cfg: DepthCacheConfig,
    actions: Float[Array, "H A"],
    in_force: Float[Array, ""] | float = jnp.nan,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """``(motion, gripper_range)`` of an action chunk.

    motion: mean over the chunk of the end-effector translation norm per step (action units).
    gripper_range: max − min of the gripper commands over the chunk and ``in_force`` (the command
      being executed when the chunk starts; NaN = unknown, ignored). Non-finite actions count as 0.
    """
    actions = jnp.nan_to_num(actions.astype(jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)
    translation = actions[:, jnp.array(cfg.actions.translation)]
    motion = jnp.linalg.norm(translation, axis=-1).mean()
    gripper = actions[:, cfg.actions.gripper]
    in_force = jnp.asarray(in_force, jnp.float32)
    known = jnp.isfinite(in_force)
    high = jnp.maximum(gripper.max(), jnp.where(known, in_force, -jnp.inf))
    low = jnp.minimum(gripper.min(), jnp.where(known, in_force, jnp.inf))
    return motion, high - low


def aux_transition(
    cfg: DepthCacheConfig,
    mode: Int[Array, ""],
    in_force: Float[Array, ""],
    actions: Float[Array, "H A"],
) -> tuple[Int[Array, ""], Float[Array, ""]]:
    """Next mode of the two-state machine given the last predicted chunk.

    Returns:
      ``(mode, in_force)``: the new mode and the gripper command now in force (the chunk's first).
    """
    motion, gripper_range = chunk_signals(cfg, actions, in_force)
    stable = gripper_range <= cfg.aux_gripper_change
    to_merge = stable & (motion > cfg.aux_motion_high)
    # The paper's Full-View condition is a gripper change with small motion; `aux_full_when_slow`
    # also leaves Merge on small motion alone (fine manipulation is not transit).
    to_full = ((~stable) | cfg.aux_full_when_slow) & (motion < cfg.aux_motion_low)
    mode = jnp.where(to_merge, AUX_MERGE, jnp.where(to_full, AUX_FULL, mode))
    first = jnp.nan_to_num(actions[0, cfg.actions.gripper].astype(jnp.float32), nan=0.0)
    return mode.astype(jnp.int32), first


def spread_attention(
    attention: Float[Array, " N"], previous: Int[Array, " N"]
) -> Float[Array, " N"]:
    """Per-patch attention from the slot attention of the call made on ``previous``'s tokens.

    A merged token's attention arrives summed in its representative's slot (`model_call`); each of
    the group's patches gets an equal share, so a large group does not look attended for its size.
    ``previous``: for each patch the view-local representative it was merged into (the identity
    after a Full-View frame, where this returns ``attention`` unchanged).
    """
    size = jnp.zeros(attention.shape, jnp.float32).at[previous].add(1.0)
    return attention[previous] / size[previous]


def aux_merge_count(cfg: DepthCacheConfig, num: int) -> int:
    """A view of ``num`` patches' Merge count at ``aux_merge_ratio``: ⌊ratio · num⌋ (a hair of
    slack so that e.g. 0.35 · 20 is 7, not 6)."""
    return int(cfg.aux_merge_ratio * num + 1e-4)


def aux_merge_counts(cfg: DepthCacheConfig) -> tuple[int, ...]:
    """Each auxiliary view's Merge count at ``aux_merge_ratio``, view by view."""
    return tuple(aux_merge_count(cfg, cfg.views[i].num_patches) for i in cfg.auxiliary_indices)


def aux_allowance(
    cfg: DepthCacheConfig, credit: Float[Array, ""], unmerged: Int[Array, ""]
) -> tuple[Int[Array, ""], ...]:
    """How many tokens each auxiliary view may remove this frame under ``cfg.rho_floor``.

    ``credit``: Σ (kept − rho_floor · N) over the episode's earlier calls; ``unmerged``: the tokens
    this frame keeps if no auxiliary view merges. Removing R keeps the running mean at or above the
    floor while ``credit + unmerged − R − rho_floor · N ≥ 0``, so R = ⌊credit + unmerged −
    rho_floor · N⌋, clipped to ``[0, Σ_v ⌊aux_merge_ratio · N_v⌋]`` and shared over the views in
    proportion to their patches (each at most its own count).
    """
    caps = aux_merge_counts(cfg)
    sizes = [cfg.views[i].num_patches for i in cfg.auxiliary_indices]
    room = jnp.floor(credit + unmerged.astype(jnp.float32) - cfg.rho_floor * cfg.num_tokens)
    total = jnp.clip(room, 0, sum(caps)).astype(jnp.int32)
    return tuple(
        jnp.minimum(cap, total * size // sum(sizes)).astype(jnp.int32)
        for cap, size in zip(caps, sizes, strict=True)
    )


def aux_reduce(
    cfg: DepthCacheConfig,
    tokens: Float[Array, "N D"],
    mode: Int[Array, ""],
    excluded: Bool[Array, " N"] | None = None,
    attention: Float[Array, " N"] | None = None,
    previous: Int[Array, " N"] | None = None,
    wanted: Int[Array, ""] | None = None,
) -> Int[Array, " N"]:
    """The wrist view's topology for this frame: identity in Full-View, a uniform merge in Merge.

    Merge removes ``⌊aux_merge_ratio · N⌋`` tokens by bipartite soft matching over the whole view
    (one region, no protection), in as many rounds as the ratio needs. ``excluded`` patches (the
    non-finite tokens, see `depthcache_jax.sanitize`) take no part: they stay their own tokens.
    With ``cfg.aux_protect``, neither do the patches whose attention exceeds μ + ``attention_std``·σ
    of the view: ``attention`` per patch, or per slot of ``previous``'s topology (the one the view
    was last reduced with), which `spread_attention` takes back to the patches. Both happen only in
    Merge, so a Full-View frame costs nothing for them on the CPU. ``wanted``: remove this many
    instead (`aux_allowance`, at most ⌊``aux_merge_ratio`` · N⌋, which sets the rounds).
    """
    num = tokens.shape[0]
    identity = jnp.arange(num, dtype=jnp.int32)
    if wanted is None:
        wanted = aux_merge_count(cfg, num)
    wanted = jnp.reshape(jnp.asarray(wanted, jnp.int32), (1,))
    excluded = jnp.zeros((num,), bool) if excluded is None else excluded

    def merge():
        out = excluded
        if cfg.aux_protect and attention is not None:
            per_patch = attention if previous is None else spread_attention(attention, previous)
            out = out | attention_protection(per_patch, cfg.attention_std)
        region = jnp.where(out, -1, 0).astype(jnp.int32)
        return merge_rounds(tokens, identity, region, wanted, cfg.aux_rounds)[0]

    # On the CPU at batch 1 the Full-View branch costs nothing; on a GPU and under vmap both run
    # and one is selected (`branch.cond`).
    return branch.cond(mode == AUX_MERGE, merge, lambda: identity)
