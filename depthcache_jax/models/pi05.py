"""pi0.5 as openpi runs it: image encoding, prefix KV cache, flow-matching sampling, training loss.

The prefix is ``[image tokens (T_img) | text tokens (L)]``, all bidirectional (openpi's ``ar_mask``
all False), padding excluded; the suffix is the ``H`` action tokens, which see the valid prefix and
each other, while the prefix never sees them. `sample_actions` runs one prefix pass with the prefix
expert only, keeps its per-layer K/V (after RoPE) as a read-only cache, then integrates the flow
with ``num_steps`` Euler steps from noise at t=1 to t=0, each a suffix pass of the action expert
that attends to the cache plus its own K/V (openpi's ``sample_actions``).

Everything is batched: arrays carry a leading batch axis ``B`` (no unbatched convenience; ``vmap``
or add ``[None]``).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from depthcache_jax.models.config import ModelConfig
from depthcache_jax.models.gemma import Block, Gemma
from depthcache_jax.models.siglip import Siglip, check_images

# Python-level trace counter (diagnostics and the "compiles once per token length" test): each
# trace of a jitted entry point increments its name's count.
TRACES: collections.Counter[str] = collections.Counter()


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


@struct.dataclass
class _Segment:
    """A contiguous slice of layers and the prefix its K/V cache covers (a pytree: benchmarks jit
    the prefix pass and the Euler step apart)."""

    start: int = struct.field(pytree_node=False)
    stop: int = struct.field(pytree_node=False)
    mask: jax.Array  # [B, P_seg] valid prefix keys
    bias: jax.Array | None  # [B, P_seg] proportional-attention logit bias
    cache: tuple[jax.Array, jax.Array]  # ([n, B, P_seg, K, H], same)


def _dtype(config: ModelConfig) -> jnp.dtype:
    return jnp.dtype(config.dtype)


def _vision(config: ModelConfig) -> Siglip:
    return Siglip(config.vision, config.width, _dtype(config))


def _llm(config: ModelConfig, depth: int | None = None) -> Gemma:
    return Gemma(config, config.depth if depth is None else depth)


def _dense_params(key: jax.Array, in_dim: int, out_dim: int) -> dict[str, jax.Array]:
    kernel = jax.random.normal(key, (in_dim, out_dim), jnp.float32) / np.sqrt(in_dim)
    return {"bias": jnp.zeros((out_dim,), jnp.float32), "kernel": kernel}


def _dense(params: Mapping[str, jax.Array], x: jax.Array) -> jax.Array:
    """openpi's ``nnx.Linear`` heads (no dtype): computed in the promoted dtype of input and kernel,
    so f32 inputs (noisy actions, the time embedding) promote bf16 weights to f32."""
    dtype = jnp.promote_types(x.dtype, params["kernel"].dtype)
    return x.astype(dtype) @ params["kernel"].astype(dtype) + params["bias"].astype(dtype)


@functools.partial(jax.jit, static_argnames="config")
def init_params(config: ModelConfig, key: jax.Array) -> dict:
    """Random parameters with openpi's tree (``PaliGemma/img``, ``PaliGemma/llm``, four heads).

    Params are created in ``config.param_dtype`` (float32 like openpi); jitted. As in openpi, the
    adaptive-norm ``Dense_0`` layers start at zero, so a freshly initialised action expert ignores
    the prefix until trained (tests perturb them). For the full config build
    the tree abstractly: ``jax.eval_shape(functools.partial(init_params, config), key)``.

    Returns:
      nested dict ``{"PaliGemma": {"img": ..., "llm": ...}, "action_in_proj": {...},
      "action_out_proj": {...}, "time_mlp_in": {...}, "time_mlp_out": {...}}``.
    """
    keys = jax.random.split(key, 6)
    size = config.vision.image_size
    action_width = config.action_expert.width
    img = _vision(config).init(keys[0], jnp.zeros((1, size, size, 3), jnp.float32))["params"]
    llm = _llm(config).init(
        keys[1],
        jnp.zeros((1, 2), jnp.int32),
        jnp.zeros((1, 2, action_width), _dtype(config)),
        jnp.zeros((1, action_width), jnp.float32),
        method=Gemma.init_all,
    )["params"]
    params = {
        "PaliGemma": {"img": img, "llm": llm},
        "action_in_proj": _dense_params(keys[2], config.action_dim, action_width),
        "action_out_proj": _dense_params(keys[3], action_width, config.action_dim),
        "time_mlp_in": _dense_params(keys[4], action_width, action_width),
        "time_mlp_out": _dense_params(keys[5], action_width, action_width),
    }
    return jax.tree.map(lambda p: p.astype(config.param_dtype), params)


_RANDOM_POOL = (1 << 24) - 3  # a prime: rows of any width start at different pool offsets


@functools.partial(jax.jit, static_argnames=("config", "dtype"))
def random_params(config: ModelConfig, key: jax.Array, dtype: str | None = None) -> dict:
    """Random parameters of openpi's tree drawn directly in ``dtype`` on the device (benchmarks).

    Unlike `init_params` nothing is zero (openpi zero-initialises the adaptive norms, which would
    make a fresh action expert ignore the prefix and hide differences between runtimes), and no
    float32 copy is made: pi0.5 in bf16 is 6.7 GB. One normal draw of at most 2^24 values is
    spread over the leaves (consecutive, wrapping around for a larger model), so the call compiles
    in seconds whatever the tree. Matrices get std ``fan_in^-1/2`` (fan-in read off the
    second-to-last axis), vectors and small kernels 0.1. ``dtype`` defaults to ``config.dtype``.
    """
    dtype = jnp.dtype(config.dtype if dtype is None else dtype)
    abstract = jax.eval_shape(functools.partial(init_params, config), key)
    leaves, treedef = jax.tree.flatten(abstract)
    total = sum(leaf.size for leaf in leaves)
    pool_size = min(total, _RANDOM_POOL)
    pool = jax.random.normal(key, (pool_size,), dtype)
    drawn, offset = [], 0
    for leaf in leaves:
        if offset + leaf.size <= pool_size:
            values = jax.lax.slice(pool, (offset,), (offset + leaf.size,))
        else:
            index = (jnp.arange(leaf.size, dtype=jnp.uint32) + np.uint32(offset)) % pool_size
            values = pool[index]
        offset = (offset + leaf.size) % pool_size
        std = 0.1 if leaf.ndim < 2 or leaf.shape[-2] <= 3 else leaf.shape[-2] ** -0.5
        drawn.append(values.reshape(leaf.shape) * jnp.asarray(std, dtype))
    return jax.tree.unflatten(treedef, drawn)


# ---- images -----------------------------------------------------------------------------------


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


@functools.partial(jax.jit, static_argnames="config")
def encode_images(
    config: ModelConfig, params: Mapping, images: Mapping[str, jax.Array]
) -> tuple[jax.Array, ...]:
    """SigLIP + projector on each camera: the image tokens the compressor and the LLM see.

    Args:
      config: the model config (static).
      params: the model params (only ``PaliGemma/img`` is read).
      images: camera name → ``[B, h, w, 3]`` uint8, or float in [-1, 1]; any subset of
        ``config.cameras`` (a camera left out is not encoded, e.g. the lean layout's dropped
        right wrist). Each is resized with padding to ``config.vision.image_size``.

    Returns:
      a tuple, in ``config.cameras`` order over the given cameras, of ``[B, N_patch, W]`` tokens
      (``N_patch = grid²``, 256 for pi0.5; ``W`` the LLM width, 2048) in the compute dtype. As in
      openpi, image tokens are not scaled by sqrt(W).
    """
    TRACES["encode_images"] += 1
    unknown = sorted(set(images) - set(config.cameras))
    if unknown:
        raise ValueError(f"images: unknown cameras {unknown}; the config has {config.cameras}")
    names = [name for name in config.cameras if name in images]
    if not names:
        raise ValueError(f"images: no camera given; the config has {config.cameras}")
    processed = [preprocess_image(config, images[name]) for name in names]
    batches = {name: x.shape[0] for name, x in zip(names, processed)}
    if len(set(batches.values())) != 1:
        raise ValueError(f"images: cameras differ in batch size: {batches}")
    stacked = jnp.concatenate(processed, axis=0)
    check_images(config.vision, stacked)
    if config.runtime == "fast":
        from depthcache_jax.models import fast

        tokens = fast.encode(config, fast.prepare(config, params), stacked)
    else:
        tokens = _vision(config).apply({"params": _tree(params)["PaliGemma"]["img"]}, stacked)
    return tuple(jnp.split(tokens, len(names), axis=0))


def _tree(params):
    """The openpi tree (the reference runtime cannot read `fast.RuntimeParams`)."""
    if not isinstance(params, Mapping):
        raise TypeError(
            f"params: the reference runtime needs the openpi parameter tree, got "
            f"{type(params).__name__} (RuntimeParams are for ModelConfig.runtime='fast')"
        )
    return params


def concat_cameras(
    tokens: Sequence[jax.Array], camera_mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Per-camera tokens → ``(image_tokens [B, C·N, W], image_mask [B, C·N])``.

    ``camera_mask`` ``[B, C]`` bool is repeated over each camera's tokens, as openpi does (a masked
    camera keeps its slots: openpi's fixed layout); None means every camera is valid.
    """
    batch = tokens[0].shape[0]
    if camera_mask is None:
        camera_mask = jnp.ones((batch, len(tokens)), bool)
    masks = [
        jnp.broadcast_to(camera_mask[:, index, None], x.shape[:2]) for index, x in enumerate(tokens)
    ]
    return jnp.concatenate(list(tokens), axis=1), jnp.concatenate(masks, axis=1)


# ---- prefix layout ------------------------------------------------------------------------------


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


def _check_inputs(config, image_tokens, image_mask, image_positions, text_tokens, text_mask, sizes):
    if image_tokens.ndim != 3 or image_tokens.shape[-1] != config.width:
        raise ValueError(
            f"image_tokens: expected shape (B, T_img, {config.width}), got {image_tokens.shape}"
        )
    batch, num_image = image_tokens.shape[:2]
    expected = {
        "image_mask": ((batch, num_image), image_mask),
        "image_positions": ((batch, num_image), image_positions),
        "image_sizes": ((batch, num_image), sizes),
        "text_tokens": ((batch, text_tokens.shape[-1]), text_tokens),
        "text_mask": ((batch, text_tokens.shape[-1]), text_mask),
    }
    for name, (shape, value) in expected.items():
        if value is not None and tuple(value.shape) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(value.shape)}")
    if image_mask.dtype != jnp.bool_ or text_mask.dtype != jnp.bool_:
        raise ValueError(
            f"image_mask/text_mask: expected bool, got {image_mask.dtype}/{text_mask.dtype}"
        )


def _attention_layers(config: ModelConfig, layers: Sequence[int] | None) -> tuple[int, ...]:
    if layers is None:
        return tuple(range(config.depth))
    layers = tuple(int(layer) for layer in layers)
    bad = [layer for layer in layers if not 0 <= layer < config.depth]
    if bad or not layers:
        raise ValueError(
            f"attention_layers: expected a non-empty set of layers in [0, {config.depth}), got "
            f"{layers}"
        )
    return layers


def _run_layers(config, llm_params, start, stop, xs, positions, mask, bias, cond, weight, cache):
    """Layers ``start .. stop-1`` of the stacked params, as one scan.

    The whole stack runs through the linen ``nn.scan`` of `Gemma`. A part of it (FastV's two
    segments) scans over layer indices and reads each layer's weights with a dynamic index into the
    full stacked params: slicing ``params[start:stop]`` instead would copy the layers' weights
    (≈3.6 GB in bf16 for Gemma-2B layers 2..17) on every call.
    """
    if (start, stop) == (0, config.depth):
        return _llm(config).apply(
            {"params": llm_params}, xs, positions, mask, bias, cond, weight, cache,
            method=Gemma.run_layers,
        )  # fmt: skip
    block = Block(
        (config.prefix_expert, config.action_expert), _dtype(config), config.rope_max_wavelength
    )
    stacked = llm_params["layers"]

    def body(carry, inputs):
        layer, layer_cache = inputs
        layer_params = jax.tree.map(
            lambda p: jax.lax.dynamic_index_in_dim(p, layer, keepdims=False), stacked
        )
        return block.apply(
            {"params": layer_params}, carry, positions, mask, bias, cond, weight, layer_cache
        )

    return jax.lax.scan(body, xs, (jnp.arange(start, stop), cache))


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


def _time_condition(config: ModelConfig, params: Mapping, time: jax.Array) -> jax.Array:
    """pi0.5's adaRMS condition: sincos(t) → time_mlp_in → swish → time_mlp_out → swish.

    In float32, as openpi: the embedding is f32 and promotes the (bf16) MLP weights.
    """
    emb = posemb_sincos(
        time, config.action_expert.width, config.time_min_period, config.time_max_period
    )
    hidden = jax.nn.swish(_dense(params["time_mlp_in"], emb))
    return jax.nn.swish(_dense(params["time_mlp_out"], hidden))


def _embed_prefix(config, params, image_tokens, text_tokens):
    text = _llm(config).apply(
        {"params": params["PaliGemma"]["llm"]}, text_tokens, method=Gemma.embed
    )
    return jnp.concatenate([image_tokens.astype(_dtype(config)), text], axis=1)


def _text_query_weight(num_image: int, text_mask: jax.Array) -> jax.Array:
    """``[B, T_img + L]``: 1/(valid text count) on valid text rows, 0 elsewhere (mean over rows)."""
    count = jnp.maximum(text_mask.sum(axis=1, keepdims=True), 1).astype(jnp.float32)
    text_weight = text_mask.astype(jnp.float32) / count
    return jnp.concatenate([jnp.zeros((text_mask.shape[0], num_image)), text_weight], axis=1)


def _take(x: jax.Array, index: jax.Array) -> jax.Array:
    """Gathers along axis 1 with ``index`` ``[B, k]`` (trailing dims kept)."""
    index = index.reshape(index.shape + (1,) * (x.ndim - 2))
    return jnp.take_along_axis(x, index, axis=1)


def _prefix_pass(
    config,
    params,
    image_tokens,
    image_mask,
    image_positions,
    text_tokens,
    text_mask,
    image_sizes,
    prune,
):
    """Runs the prefix expert over the prefix; returns cache segments, per-layer attention
    ``[depth, B, T_img]`` in original image slots, the suffix offset and the kept mask."""
    llm_params = params["PaliGemma"]["llm"]
    batch, num_image = image_mask.shape
    hidden = _embed_prefix(config, params, image_tokens, text_tokens)
    mask = jnp.concatenate([image_mask, text_mask], axis=1)
    positions, offset = prefix_positions(image_mask, text_mask, image_positions)
    bias = _key_bias(image_mask, text_mask, image_sizes)
    weight = _text_query_weight(num_image, text_mask)

    bounds = [0, config.depth] if prune is None else [0, prune.layer, config.depth]
    segments, stats = [], []
    index = jnp.broadcast_to(jnp.arange(num_image), (batch, num_image))  # original image slots
    kept = image_mask
    for start, stop in zip(bounds[:-1], bounds[1:]):
        if start > 0:  # FastV: rank by the last full layer's text→image attention, keep top-k
            scores = jnp.where(image_mask, stats[-1][-1], -jnp.inf)
            _, top = jax.lax.top_k(scores, prune.keep)
            top = jnp.sort(top, axis=1)
            index = top
            kept = jnp.zeros_like(image_mask).at[jnp.arange(batch)[:, None], top].set(True)
            kept = kept & image_mask
            select = lambda x, top=top: jnp.concatenate(
                [_take(x[:, :num_image], top), x[:, num_image:]], axis=1
            )
            hidden, mask, positions, weight = map(select, (hidden, mask, positions, weight))
            bias = None if bias is None else select(bias)
        attn_mask = mask[:, None, :] & mask[:, :, None]
        (hidden, _), (cache, stat) = _run_layers(
            config, llm_params, start, stop, (hidden, None), positions, attn_mask, bias, None,
            weight, None,
        )  # fmt: skip
        image_stat = stat[:, :, : index.shape[1]]
        if start > 0:  # scatter the kept tokens' attention back to their original slots
            full = jnp.zeros((stop - start, batch, num_image), jnp.float32)
            image_stat = full.at[:, jnp.arange(batch)[:, None], index].set(image_stat)
        stats.append(image_stat)
        segments.append(_Segment(start, stop, mask, bias, cache))
    return segments, jnp.concatenate(stats, axis=0), offset, kept


def _suffix_velocity(config, params, segments, offset, x_t, time):
    """One suffix pass: the action expert on ``x_t`` ``[B, H, A]`` at ``time`` → ``v_t``.

    As openpi: ``action_in_proj`` runs in f32 (``x_t`` is f32) and its output is cast to the compute
    dtype; ``v_t`` comes out of ``action_out_proj`` in the compute dtype (bf16 at inference).
    """
    dtype = _dtype(config)
    batch, horizon, _ = x_t.shape
    cond = _time_condition(config, params, jnp.broadcast_to(time, (batch,)))
    hidden = _dense(params["action_in_proj"], x_t).astype(dtype)
    positions = offset[:, None] + jnp.arange(horizon, dtype=jnp.int32)[None, :]
    llm_params = params["PaliGemma"]["llm"]
    for seg in segments:
        prefix_keys = jnp.broadcast_to(seg.mask[:, None, :], (batch, horizon, seg.mask.shape[1]))
        attn_mask = jnp.concatenate([prefix_keys, jnp.ones((batch, horizon, horizon), bool)], -1)
        bias = None
        if seg.bias is not None:
            bias = jnp.concatenate([seg.bias, jnp.zeros((batch, horizon), jnp.float32)], axis=1)
        (_, hidden), _ = _run_layers(
            config, llm_params, seg.start, seg.stop, (None, hidden), positions, attn_mask, bias,
            cond, None, seg.cache,
        )  # fmt: skip
    _, out = _llm(config).apply({"params": llm_params}, (None, hidden), cond, method=Gemma.final)
    return _dense(params["action_out_proj"], out)


@functools.partial(jax.jit, static_argnames=("config", "attention_layers", "prune"))
def sample_actions(
    config: ModelConfig,
    params: Mapping,
    image_tokens: jax.Array,
    image_mask: jax.Array,
    image_positions: jax.Array | None,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    key: jax.Array,
    *,
    state: jax.Array | None = None,
    image_sizes: jax.Array | None = None,
    noise: jax.Array | None = None,
    attention_layers: tuple[int, ...] | None = None,
    prune: FastVPrune | None = None,
):
    """Flow-matching action sampling on (possibly compressed) image tokens; jitted.

    One prefix pass fills a per-layer K/V cache; then ``config.num_steps`` Euler steps
    ``x ← x + dt·v(x, t)``, ``dt = −1/num_steps``, from noise at t=1 to t=0, each a suffix pass of
    the action expert over the read-only cache (openpi's ``sample_actions``). Compiles once per
    static shape (``T_img``, ``L``, ``B``) and static option set.

    Args:
      config: model config (static).
      params: the model params (`init_params` / `load_openpi_params` tree).
      image_tokens: ``[B, T_img, W]`` image tokens already concatenated over cameras (any static
        ``T_img``: openpi's fixed 3×256, a lean subset, or a compressor's output).
      image_mask: ``[B, T_img]`` bool, valid image tokens (invalid ones are never attended to).
      image_positions: ``[B, T_img]`` int position ids, or None for openpi's cumsum(mask) − 1;
        see `prefix_positions` for how text and the suffix offset follow.
      text_tokens: ``[B, L]`` int token ids (`Tokenizer.encode`); ``L`` is any static length.
      text_mask: ``[B, L]`` bool, valid text tokens.
      key: PRNG key for the initial noise (unused when ``noise`` is given).
      state: must be None: pi0.5 has no continuous state input (no ``state_proj``); the state
        enters through the prompt (``Tokenizer.encode(prompt, state=...)``), as in openpi.
      image_sizes: ``[B, T_img]`` patches per image token; when given, log(size) is added to the
        logits of those keys in the prefix and suffix passes (ToMe's proportional attention).
        None (default) is off; all sizes 1 equals off.
      noise: ``[B, H, A]`` initial noise; default ``normal(key)``.
      attention_layers: static tuple of layers averaged into ``attention``; None = all layers.
      prune: static `FastVPrune` or None.

    Returns:
      ``(actions [B, H, A] float32, attention [B, T_img] float32)``, plus ``kept [B, T_img] bool``
      (the image tokens FastV kept) as a third output only when ``prune`` is given. ``attention``
      is, for each image token, the prefix-pass softmax probability it receives, averaged over
      heads, over the valid text queries (padding rows excluded) and over ``attention_layers``
      (each row normalised over all valid prefix keys, as the softmax gives; 0 for invalid image
      tokens; with ``prune``, layers after the cut are normalised over the kept keys and give 0 to
      pruned tokens). It is computed inside the layer scan; the probability tensor never leaves a
      layer.
    """
    TRACES["sample_actions"] += 1
    if state is not None:
        raise ValueError(
            "sample_actions: pi0.5 takes no continuous `state`; put the normalised state into the "
            "prompt with Tokenizer.encode(prompt, state=...)"
        )
    _check_inputs(
        config, image_tokens, image_mask, image_positions, text_tokens, text_mask, image_sizes
    )
    batch, num_image = image_mask.shape
    if prune is not None and not (1 <= prune.layer < config.depth and 1 <= prune.keep <= num_image):
        raise ValueError(
            f"prune: need 1 <= layer < {config.depth} and 1 <= keep <= T_img={num_image}, "
            f"got {prune}"
        )
    layers = _attention_layers(config, attention_layers)
    shape = (batch, config.action_horizon, config.action_dim)
    if noise is None:
        noise = jax.random.normal(key, shape, jnp.float32)
    elif tuple(noise.shape) != shape:
        raise ValueError(f"noise: expected shape {shape}, got {tuple(noise.shape)}")

    if config.runtime == "fast":
        from depthcache_jax.models import fast

        actions, attention, kept = fast.sample(
            config, params, image_tokens, image_mask, image_positions, text_tokens, text_mask,
            noise, image_sizes, layers, prune,
        )  # fmt: skip
        return (actions, attention) if prune is None else (actions, attention, kept)

    params = _tree(params)
    segments, stats, offset, kept = _prefix_pass(
        config, params, image_tokens, image_mask, image_positions, text_tokens, text_mask,
        image_sizes, prune,
    )  # fmt: skip
    attention = jnp.mean(stats[jnp.asarray(layers)], axis=0)
    attention = jnp.where(image_mask, attention, 0.0)
    dt = -1.0 / config.num_steps

    def euler_step(_, carry):
        x_t, time = carry  # the time advances by dt in f32, as openpi's (see `euler_times`)
        v_t = _suffix_velocity(config, params, segments, offset, x_t, time)
        return euler_update(x_t, v_t, config.num_steps), time + dt

    start = (noise.astype(jnp.float32), jnp.float32(1.0))
    actions, _ = jax.lax.fori_loop(0, config.num_steps, euler_step, start)
    if prune is None:
        return actions, attention
    return actions, attention, kept


# ---- training -----------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames="config")
def joint_velocity(
    config: ModelConfig,
    params: Mapping,
    image_tokens: jax.Array,
    image_mask: jax.Array,
    image_positions: jax.Array | None,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    x_t: jax.Array,
    time: jax.Array,
    *,
    image_sizes: jax.Array | None = None,
) -> jax.Array:
    """``v_t`` ``[B, H, A]`` at time ``t`` ``[B]`` (openpi's training path).

    The reference runtime runs both experts together in every layer with the block-causal mask
    (prefix ↔ prefix, suffix → prefix and suffix ↔ suffix), as openpi does; the fast runtime
    (`fast.velocity`, the default) computes the same function as a prefix pass then one suffix
    pass over its K/V cache, with the unrolled, fused layers of inference.
    """
    _check_inputs(
        config, image_tokens, image_mask, image_positions, text_tokens, text_mask, image_sizes
    )
    if x_t.ndim != 3 or x_t.shape[0] != image_tokens.shape[0]:
        raise ValueError(
            f"x_t: expected shape (B={image_tokens.shape[0]}, H, A), got {tuple(x_t.shape)}"
        )
    if time.shape != (x_t.shape[0],):
        raise ValueError(f"time: expected shape ({x_t.shape[0]},), got {tuple(time.shape)}")
    if config.runtime == "fast":
        from depthcache_jax.models import fast

        return fast.velocity(
            config, params, image_tokens, image_mask, image_positions, text_tokens, text_mask,
            x_t, time, image_sizes,
        )  # fmt: skip
    dtype = _dtype(config)
    params = _tree(params)
    batch, horizon, _ = x_t.shape
    prefix = _embed_prefix(config, params, image_tokens, text_tokens)
    prefix_mask = jnp.concatenate([image_mask, text_mask], axis=1)
    positions, offset = prefix_positions(image_mask, text_mask, image_positions)
    suffix_positions = offset[:, None] + jnp.arange(horizon, dtype=jnp.int32)[None, :]
    positions = jnp.concatenate([positions, suffix_positions], axis=1)
    length = prefix_mask.shape[1]
    keys = jnp.concatenate([prefix_mask, jnp.ones((batch, horizon), bool)], axis=1)
    is_suffix = jnp.arange(length + horizon) >= length
    # block-causal: a query sees keys of its own block or earlier (prefix block 0, suffix block 1)
    allowed = is_suffix[:, None] | ~is_suffix[None, :]
    attn_mask = allowed[None] & keys[:, None, :] & keys[:, :, None]
    bias = _key_bias(image_mask, text_mask, image_sizes)
    if bias is not None:
        bias = jnp.concatenate([bias, jnp.zeros((batch, horizon), jnp.float32)], axis=1)
    cond = _time_condition(config, params, time)
    suffix = _dense(params["action_in_proj"], x_t).astype(dtype)
    xs, _ = _run_layers(
        config, params["PaliGemma"]["llm"], 0, config.depth, (prefix, suffix), positions,
        attn_mask, bias, cond, None, None,
    )  # fmt: skip
    _, out = _llm(config).apply(
        {"params": params["PaliGemma"]["llm"]}, xs, cond, method=Gemma.final
    )
    return _dense(params["action_out_proj"], out).astype(jnp.float32)


def compute_loss(
    config: ModelConfig,
    params: Mapping,
    image_tokens: jax.Array,
    image_mask: jax.Array,
    image_positions: jax.Array | None,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    actions: jax.Array,
    key: jax.Array,
    *,
    image_sizes: jax.Array | None = None,
    noise: jax.Array | None = None,
    time: jax.Array | None = None,
    dim_weight: jax.Array | None = None,
) -> jax.Array:
    """Flow-matching loss per action step ``[B, H]`` (openpi's ``compute_loss``).

    ``t ~ Beta(1.5, 1)·0.999 + 0.001``, ``x_t = t·noise + (1 − t)·actions``, target
    ``u_t = noise − actions``; the loss is ``mean_A (v_t − u_t)²``. ``actions`` ``[B, H, A]`` are
    normalised and padded to ``config.action_dim``. ``noise`` ``[B, H, A]`` and ``time`` ``[B]``
    may be given (then ``key`` is not used for them). ``dim_weight`` ``[A]`` (not in openpi; None
    is its plain mean) makes the mean over action dims a weighted one, ``Σ w_a e_a / Σ w_a``,
    e.g. to weigh down the zero padding of a robot with fewer than ``A`` action dims.
    """
    if actions.ndim != 3 or actions.shape[-1] != config.action_dim:
        raise ValueError(
            f"actions: expected shape (B, H, {config.action_dim}) (normalised, padded to "
            f"action_dim), got {tuple(actions.shape)}"
        )
    if noise is not None and noise.shape != actions.shape:
        raise ValueError(f"noise: expected shape {tuple(actions.shape)}, got {tuple(noise.shape)}")
    noise_key, time_key = jax.random.split(key)
    batch = actions.shape[0]
    if noise is None:
        noise = jax.random.normal(noise_key, actions.shape, jnp.float32)
    if time is None:
        time = jax.random.beta(time_key, 1.5, 1.0, (batch,)) * 0.999 + 0.001
    x_t = time[:, None, None] * noise + (1.0 - time[:, None, None]) * actions
    v_t = joint_velocity(
        config, params, image_tokens, image_mask, image_positions, text_tokens, text_mask, x_t,
        time, image_sizes=image_sizes,
    )  # fmt: skip
    error = jnp.square(v_t - (noise - actions))
    if dim_weight is None:
        return jnp.mean(error, axis=-1)
    if dim_weight.shape != (actions.shape[-1],):
        raise ValueError(
            f"dim_weight: expected shape ({actions.shape[-1]},), got {tuple(dim_weight.shape)}"
        )
    weight = dim_weight.astype(jnp.float32)
    return jnp.sum(error * weight, axis=-1) / jnp.sum(weight)
