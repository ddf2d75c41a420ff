"""Pixel depth → patch depth with validity, and depth-gradient edges (Sec. III-B1).

A pixel is *invalid* when its depth is 0, negative, NaN or inf (RealSense holes read 0). Invalid
pixels never enter a statistic: patch depth is the median (or mean) of the valid pixels only, and an
edge is a depth jump between two adjacent *valid* pixels. A patch with too few valid pixels has
unknown depth (``valid = False``); callers give it a conservative treatment (its own region at
r_min, never an edge, static, ignored by re-initialization).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

# Depths below this are treated as holes (some sensors report tiny positive values for "no return").
MIN_DEPTH = 1e-6


def valid_pixels(depth: Float[Array, "H W"]) -> Bool[Array, "H W"]:
    """True where the depth reading is usable: finite and strictly positive."""
    return jnp.isfinite(depth) & (depth > MIN_DEPTH)


def to_patches(image: Array, grid: tuple[int, int]) -> Array:
    """``[H, W]`` → ``[P, ph*pw]``: the pixels of each patch, patches in raster order."""
    rows, cols = grid
    height, width = image.shape
    patch_h, patch_w = height // rows, width // cols
    blocks = image.reshape(rows, patch_h, cols, patch_w).transpose(0, 2, 1, 3)
    return blocks.reshape(rows * cols, patch_h * patch_w)


def patch_depth(
    depth: Float[Array, "H W"],
    grid: tuple[int, int],
    reduce: str = "median",
    min_valid_fraction: float = 0.25,
) -> tuple[Float[Array, " P"], Bool[Array, " P"], Float[Array, " P"]]:
    """Pools a metric depth map to the patch grid.

    Args:
      depth: ``[H, W]`` z-depth in metres; invalid pixels allowed.
      grid: ``(rows, cols)`` patch grid; ``H`` and ``W`` are multiples of it.
      reduce: ``"median"`` (robust to flying pixels at edges) or ``"mean"`` of the valid pixels.
        For an even count the median is the mean of the two middle values.
      min_valid_fraction: a patch needs at least this share of valid pixels to have a known depth.

    Returns:
      ``(depth [P], known [P], fraction [P])``: patch depth (0 where unknown), whether it is known,
      and the share of valid pixels (change detection asks for more than ``known`` does).
    """
    depth = depth.astype(jnp.float32)
    pixels = to_patches(depth, grid)
    valid = to_patches(valid_pixels(depth), grid)
    count = valid.sum(axis=1)
    if reduce == "median":
        ordered = jnp.sort(jnp.where(valid, pixels, jnp.inf), axis=1)
        low = jnp.maximum(count - 1, 0) // 2
        high = jnp.maximum(count, 1) // 2
        value = 0.5 * (
            jnp.take_along_axis(ordered, low[:, None], axis=1)[:, 0]
            + jnp.take_along_axis(ordered, high[:, None], axis=1)[:, 0]
        )
    elif reduce == "mean":
        value = jnp.where(valid, pixels, 0.0).sum(axis=1) / jnp.maximum(count, 1)
    else:
        raise ValueError(f"reduce: expected 'median' or 'mean', got {reduce!r}")
    known = count >= max(1, int(min_valid_fraction * pixels.shape[1] + 0.999999))
    fraction = count.astype(jnp.float32) / pixels.shape[1]
    return jnp.where(known, value, 0.0), known, fraction


def edge_strength(
    depth: Float[Array, "H W"], grid: tuple[int, int], relative: bool = True
) -> Float[Array, " P"]:
    """Largest depth jump between horizontally or vertically adjacent valid pixels, per patch.

    A jump between pixels ``a`` and ``b`` is ``|d_a − d_b|`` (metres) or, when ``relative``,
    ``|d_a − d_b| / min(d_a, d_b)`` so that one threshold τ_edge serves near and far surfaces. A
    jump is credited to both pixels, so an edge on a patch border marks both patches. Pairs with an
    invalid pixel contribute nothing: a hole is not an edge.

    Returns:
      ``[P]`` float32, non-negative; 0 for patches without any valid pair.
    """
    depth = depth.astype(jnp.float32)
    valid = valid_pixels(depth)
    safe = jnp.where(valid, depth, 1.0)

    def jumps(a, b, both):
        diff = jnp.abs(a - b)
        if relative:
            diff = diff / jnp.minimum(a, b)
        return jnp.where(both, diff, 0.0)

    horizontal = jumps(safe[:, 1:], safe[:, :-1], valid[:, 1:] & valid[:, :-1])
    vertical = jumps(safe[1:, :], safe[:-1, :], valid[1:, :] & valid[:-1, :])
    zero_col = jnp.zeros((depth.shape[0], 1), jnp.float32)
    zero_row = jnp.zeros((1, depth.shape[1]), jnp.float32)
    per_pixel = jnp.maximum(
        jnp.maximum(
            jnp.concatenate([horizontal, zero_col], 1), jnp.concatenate([zero_col, horizontal], 1)
        ),
        jnp.maximum(
            jnp.concatenate([vertical, zero_row], 0), jnp.concatenate([zero_row, vertical], 0)
        ),
    )
    return to_patches(per_pixel, grid).max(axis=1)
