"""depthcache_jax: DepthCache, depth-guided visual-token compression for pi0.5-style VLAs, in JAX.

Public API (pure functions over pytrees; the config is a static, hashable argument)::

    cfg = DepthCacheConfig()                      # pi0.5: third-person + wrist, 16x16x2048 each
    state = init(cfg)
    reduced, state = jax.jit(step, static_argnums=0)(cfg, state, frame)
    capacity = select_bucket(int(reduced.num_tokens), make_buckets(cfg.num_tokens))
    tokens, mask, positions = compact(reduced, capacity)   # the valid tokens, raster order
"""

from depthcache_jax.cache import init, step
from depthcache_jax.compact import compact, make_buckets, overflow_count, select_bucket
from depthcache_jax.config import ActionLayout, DepthCacheConfig, ViewSpec, ablation, preset
from depthcache_jax.types import CacheState, Frame, Reduced, check_frame

__all__ = [
    "ActionLayout",
    "CacheState",
    "DepthCacheConfig",
    "Frame",
    "Reduced",
    "ViewSpec",
    "ablation",
    "check_frame",
    "compact",
    "init",
    "make_buckets",
    "overflow_count",
    "preset",
    "select_bucket",
    "step",
]
