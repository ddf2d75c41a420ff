"""What the two model runtimes share, below both: input preprocessing, the prefix layout (position
ids, the proportional-attention bias, the text-query weights, a gather), the flow's time schedule
(sine-cosine embedding, Euler times and update) and the FastV option.

`models.pi05` (the reference runtime: openpi's linen modules and control flow) and `models.fast`
(the unrolled, fused inference runtime) both import these and never each other; `models.api` is
the public entry that dispatches between them on ``ModelConfig.runtime``. The underscored helpers
are shared between the runtimes only, not a public API.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from depthcache_jax.models.config import ModelConfig


@dataclasses.dataclass(frozen=True)
class FastVPrune:
    """FastV (Chen et al., 2024) inside the prefix pass: prune image tokens after ``layer`` layers.

    Layers ``0 .. layer-1`` see every image token; the image tokens are then ranked by the attention
    they received in layer ``layer-1`` (the last full layer, as FastV's reference code ranks by the
    previous layer's attention map), averaged over heads and over the *valid text* queries (FastV's
    paper averages over all queries; we use text queries, the same statistic as the returned
    ``attention``, so padding rows, whose softmax is uniform, never vote). The top ``keep`` valid
    image tokens, kept in their original order and with their original position ids, go on through
    layers ``layer .. depth-1``, which therefore really run on ``keep + L`` tokens: the layer scan is
    split into two scans over the stacked params, and the suffix passes attend to the two cache
    parts (full length for the first ``layer`` layers, pruned for the rest).

    Attributes:
      layer: K, the number of full layers (1 <= K < depth). FastV's usual setting is K=2.
      keep: image tokens kept (1 <= keep <= T_img; a static length).
    """

    layer: int = 2
    keep: int = 256


def resize_with_pad(
    images: jax.Array, height: int, width: int, pad_value: float = -1.0
) -> jax.Array:
    """Bilinear resize of float ``[B, h, w, C]`` in [-1, 1] to fit ``height × width`` with the
    aspect ratio kept, clipped to [-1, 1], centred and padded with ``pad_value`` (openpi's model-side
    ``resize_with_pad``; -1 is black).

    As openpi, it uses ``jax.image.resize``'s default antialiasing: a shrink (a 180×320 camera to
    224²) averages over the source pixels a target pixel covers instead of sampling two of them.
    """
    batch, in_height, in_width, channels = images.shape
    if (in_height, in_width) == (height, width):
        return images
    ratio = max(in_width / width, in_height / height)
    new_height, new_width = int(in_height / ratio), int(in_width / ratio)
    resized = jax.image.resize(images, (batch, new_height, new_width, channels), method="bilinear")
    resized = jnp.clip(resized, -1.0, 1.0)
    top = (height - new_height) // 2
    left = (width - new_width) // 2
    pads = ((0, 0), (top, height - new_height - top), (left, width - new_width - left), (0, 0))
    return jnp.pad(resized, pads, constant_values=pad_value)


def preprocess_image(config: ModelConfig, image: jax.Array) -> jax.Array:
    """``[B, h, w, 3]`` uint8 (→ x/255·2 − 1) or float in [-1, 1] → float32 at the model size."""
    if image.ndim != 4 or image.shape[-1] != 3:
        raise ValueError(f"image: expected shape (B, H, W, 3), got {image.shape}")
    if image.dtype == jnp.uint8:
        image = image.astype(jnp.float32) / 255.0 * 2.0 - 1.0
    elif not jnp.issubdtype(image.dtype, jnp.floating):
        raise ValueError(f"image: expected uint8 or float in [-1, 1], got dtype {image.dtype}")
    size = config.vision.image_size
    return resize_with_pad(image.astype(jnp.float32), size, size)


def prefix_positions(
    image_mask: jax.Array, text_mask: jax.Array, image_positions: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """RoPE position ids of the prefix ``[image | text]`` and the suffix offset.

    Two rules:

    - ``image_positions is None`` (openpi): ``positions = cumsum(prefix_mask) − 1`` over the whole
      prefix (a masked token repeats the previous id) and ``offset = prefix_mask.sum()``. Dropping
      masked tokens therefore changes no valid token's id: the lean layout is exact.
    - explicit ``image_positions`` (e.g. each merged token's representative patch index in the
      concatenated cameras): image tokens take those ids; text continues after the largest *valid*
      image id, ``text_positions = max_valid_image_id + cumsum(text_mask)`` (so the first valid text
      token gets ``max + 1``; ``max = −1`` when no image token is valid); and
      ``offset = max valid prefix id + 1``. With ``image_positions = cumsum(image_mask) − 1`` both
      rules agree.

    The suffix (action) tokens then take ``offset + arange(H)``.

    Args:
      image_mask: ``[B, T_img]`` bool.
      text_mask: ``[B, L]`` bool.
      image_positions: ``[B, T_img]`` int or None.

    Returns:
      ``(positions [B, T_img + L] int32, offset [B] int32)``.
    """
    prefix_mask = jnp.concatenate([image_mask, text_mask], axis=1)
    if image_positions is None:
        positions = jnp.cumsum(prefix_mask, axis=1, dtype=jnp.int32) - 1
        return positions, prefix_mask.sum(axis=1, dtype=jnp.int32)
    image_positions = image_positions.astype(jnp.int32)
    image_max = jnp.max(jnp.where(image_mask, image_positions, -1), axis=1)
    text_positions = image_max[:, None] + jnp.cumsum(text_mask, axis=1, dtype=jnp.int32)
    positions = jnp.concatenate([image_positions, text_positions], axis=1)
    offset = jnp.max(jnp.where(prefix_mask, positions, -1), axis=1) + 1
    return positions, offset


def _key_bias(
    image_mask: jax.Array, text_mask: jax.Array, image_sizes: jax.Array | None
) -> jax.Array | None:
    """Proportional attention (ToMe): log(size) on each valid image key, 0 on text; or None."""
    if image_sizes is None:
        return None
    sizes = jnp.maximum(image_sizes.astype(jnp.float32), 1.0)
    image_bias = jnp.where(image_mask, jnp.log(sizes), 0.0)
    return jnp.concatenate([image_bias, jnp.zeros(text_mask.shape, jnp.float32)], axis=1)


def _text_query_weight(num_image: int, text_mask: jax.Array) -> jax.Array:
    """``[B, T_img + L]``: 1/(valid text count) on valid text rows, 0 elsewhere (mean over rows)."""
    count = jnp.maximum(text_mask.sum(axis=1, keepdims=True), 1).astype(jnp.float32)
    text_weight = text_mask.astype(jnp.float32) / count
    return jnp.concatenate([jnp.zeros((text_mask.shape[0], num_image)), text_weight], axis=1)


def _take(x: jax.Array, index: jax.Array) -> jax.Array:
    """Gathers along axis 1 with ``index`` ``[B, k]`` (trailing dims kept)."""
    index = index.reshape(index.shape + (1,) * (x.ndim - 2))
    return jnp.take_along_axis(x, index, axis=1)


def posemb_sincos(time: jax.Array, width: int, min_period: float, max_period: float) -> jax.Array:
    """openpi's sine-cosine embedding of scalar times ``[B]`` → ``[B, width]`` (sin half, cos half).

    The frequencies are rounded as openpi rounds them (``1 / period · 2 · π``).
    """
    fraction = jnp.linspace(0.0, 1.0, width // 2)
    period = min_period * (max_period / min_period) ** fraction
    sinusoid = time.astype(jnp.float32)[:, None] * (1.0 / period * 2 * jnp.pi)[None, :]
    return jnp.concatenate([jnp.sin(sinusoid), jnp.cos(sinusoid)], axis=-1)


def euler_times(num_steps: int) -> np.ndarray:
    """The ``num_steps`` times openpi's sampling loop visits, ``[num_steps]`` float32.

    openpi starts at t = 1 and adds ``dt = -1/num_steps`` in float32 after every step (so t drifts
    by float rounding, e.g. 0.70000005); this reproduces that sequence exactly.
    """
    dt = np.float32(-1.0 / num_steps)
    times, time = [], np.float32(1.0)
    for _ in range(num_steps):
        times.append(time)
        time = np.float32(time + dt)
    return np.asarray(times, np.float32)


def euler_update(x_t: jax.Array, v_t: jax.Array, num_steps: int) -> jax.Array:
    """openpi's Euler update ``x_t + dt·v_t`` with ``dt = -1/num_steps`` a Python float: the
    product stays in ``v_t``'s dtype (rounded to bf16 at inference), the sum is in f32."""
    return x_t + (-1.0 / num_steps) * v_t
