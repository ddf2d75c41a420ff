"""Dual protection P = P_att ∪ P_edge (Sec. III-B1).

P_att are the patches the language model attended to during warmup (accumulated text→image
attention above μ + σ over the view's patches); P_edge are the depth edges (object boundaries).
Protected patches are never merged until the next re-initialization.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def attention_protection(
    attention_sum: Float[Array, " P"], num_std: float = 1.0
) -> Bool[Array, " P"]:
    """P_att: patches whose accumulated attention exceeds ``mean + num_std · std``.

    With constant attention (e.g. none received: all zeros) σ = 0 and nothing exceeds μ, so P_att
    is empty rather than everything.
    """
    mean = attention_sum.mean()
    std = attention_sum.std()
    return attention_sum > mean + num_std * std


def edge_protection(
    edge: Float[Array, " P"], known: Bool[Array, " P"], threshold: float
) -> Bool[Array, " P"]:
    """P_edge: patches of known depth whose largest depth jump exceeds τ_edge."""
    return known & (edge > threshold)


def protection_set(
    attention_sum: Float[Array, " P"],
    edge: Float[Array, " P"],
    known: Bool[Array, " P"],
    *,
    num_std: float,
    edge_threshold: float,
    enabled: bool = True,
) -> tuple[Bool[Array, " P"], Bool[Array, " P"]]:
    """P = P_att ∪ P_edge.

    Returns:
      ``(protected, attention_protected)``: the union and P_att alone (eq. (4) averages over P_att).
      P_att is returned even when protection is disabled (``enabled=False``, the "w/o dual
      protection" ablation), because re-initialization still needs to know where the target is;
      only the merge exemption is switched off.
    """
    p_att = attention_protection(attention_sum, num_std)
    p_edge = edge_protection(edge, known, edge_threshold)
    protected = (p_att | p_edge) if enabled else jnp.zeros_like(p_att)
    return protected, p_att
