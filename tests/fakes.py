"""Fake frames built from `ViewSpec`s (like openpi's fakes from specs), for the compressor tests.

Tokens are continuous random normals (no similarity ties); depth is a small synthetic scene (far
wall, sloping table, a box that can move); actions alternate between a transit chunk (large motion,
gripper still) and a grasp chunk (small motion, gripper closing) so DepthCache's wrist machine
changes state within a short episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from depthcache_jax.config import ViewSpec
from depthcache_jax.types import Frame

ACTION_DIM = 7
HORIZON = 4
BAD_DEPTHS = ("nan", "inf", "zero", "negative", "holes")


def small_views(
    grid: tuple[int, int] = (4, 4), token_dim: int = 16, depth_shape=(16, 16)
) -> tuple[ViewSpec, ...]:
    """The default two-camera layout (base + wrist, both with depth), shrunk for a CPU test."""
    return (
        ViewSpec("base_0_rgb", "primary", grid, token_dim, depth_shape),
        ViewSpec("left_wrist_0_rgb", "auxiliary", grid, token_dim, depth_shape),
    )


def scene_depth(shape: tuple[int, int], box_at: float = 0.0) -> np.ndarray:
    """Metric depth: far wall in the top quarter, a table sloping away, a 0.5 m box."""
    height, width = shape
    rows = np.arange(height, dtype=np.float32)[:, None]
    depth = np.where(rows < height // 4, 3.0, 0.8 + 0.3 * rows / height) * np.ones(shape)
    col = int(box_at) % max(width - width // 4, 1)
    depth[height // 2 : height // 2 + height // 4, col : col + width // 4] = 0.5
    return depth.astype(np.float32)


def corrupt_depth(depth: np.ndarray, mode: str, rng: np.random.Generator) -> np.ndarray:
    """Depth as a broken sensor delivers it: all NaN, all inf, all 0, all negative, or holes."""
    if mode == "nan":
        return np.full_like(depth, np.nan)
    if mode == "inf":
        return np.full_like(depth, np.inf)
    if mode == "zero":
        return np.zeros_like(depth)
    if mode == "negative":
        return -np.abs(depth)
    if mode == "holes":
        bad = rng.random(depth.shape) < 0.4
        values = rng.choice(np.array([0.0, np.nan, np.inf, -1.0], np.float32), size=depth.shape)
        return np.where(bad, values, depth).astype(np.float32)
    raise ValueError(f"unknown bad-depth mode {mode!r}; known: {BAD_DEPTHS}")


def fake_frame(
    views: tuple[ViewSpec, ...],
    rng: np.random.Generator,
    t: int = 0,
    bad_depth: str | None = None,
) -> Frame:
    """Frame ``t`` of a fake episode for ``views`` (tokens random, scene moving slowly)."""
    num = sum(v.num_patches for v in views)
    tokens = tuple(
        jnp.asarray(rng.normal(size=(v.num_patches, v.token_dim)).astype(np.float32)) for v in views
    )
    depths = []
    for view in views:
        if view.depth_shape is None:
            depths.append(None)
            continue
        depth = scene_depth(view.depth_shape, box_at=0.5 * t)
        depth = depth + rng.normal(scale=1e-3, size=depth.shape).astype(np.float32)
        if bad_depth is not None:
            depth = corrupt_depth(depth, bad_depth, rng)
        depths.append(jnp.asarray(depth, jnp.float32))
    actions = np.zeros((HORIZON, ACTION_DIM), np.float32)
    if (t // 3) % 2 == 0:
        actions[:, 0], actions[:, 6] = 0.8, -1.0  # transit
    else:
        actions[:, 6] = np.linspace(-1.0, 1.0, HORIZON)  # grasp
    attention = rng.random(num).astype(np.float32)
    return Frame(
        tokens=tokens,
        depth=tuple(depths),
        attention=jnp.asarray(attention),
        actions=jnp.asarray(actions),
        carrying=jnp.asarray(False),
    )


def fake_episode(
    views: tuple[ViewSpec, ...], length: int, seed: int = 0, bad_depth: str | None = None
) -> list[Frame]:
    """``length`` consecutive fake frames, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    return [fake_frame(views, rng, t, bad_depth) for t in range(length)]


def sanitized(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NumPy reference of `sanitize.sanitize_tokens` (float64): ``(clean tokens, non-finite rows)``;
    a non-finite token becomes the mean of the view's finite tokens (zeros if none is finite)."""
    tokens = np.asarray(tokens, np.float64)
    bad = ~np.isfinite(tokens).all(axis=-1)
    fill = tokens[~bad].mean(axis=0) if (~bad).any() else np.zeros(tokens.shape[-1])
    return np.where(bad[:, None], fill, tokens), bad


def with_nonfinite_tokens(frames: list[Frame], seed: int = 0) -> list[Frame]:
    """``frames`` with tokens broken as a bad encoder or a corrupted frame breaks them: one NaN
    entry, a whole token of inf or -inf, several tokens of one view, and (in frame 3) every token
    of the wrist view; frame 0 stays clean."""
    rng = np.random.default_rng(seed)
    out = []
    for t, frame in enumerate(frames):
        tokens = [np.array(x) for x in frame.tokens]
        if t == 3:
            tokens[1][:] = np.nan
        if t > 0:
            view = t % len(tokens)
            patches = rng.choice(tokens[view].shape[0], size=1 + t % 3, replace=False)
            for n, patch in enumerate(patches):
                if n == 0:
                    tokens[view][patch, rng.integers(tokens[view].shape[1])] = np.nan
                else:
                    tokens[view][patch, :] = np.inf if n == 1 else -np.inf
        out.append(frame.replace(tokens=tuple(jnp.asarray(x) for x in tokens)))
    return out


def stack(trees):
    """Stacks a list of pytrees along a new leading axis (for ``vmap`` and ``lax.scan``)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
