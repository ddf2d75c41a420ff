"""An explicit NumPy (float64) reference of the prefix pass, written from openpi's facts only.

Independent of `depthcache_jax.models` internals: it reads the params tree by key path and runs
the prefix expert layer by layer with per-example, per-head loops, returning the per-layer
text→image attention that `sample_actions` must reproduce.
"""

import numpy as np


def _rms(x, scale):
    x = np.asarray(x, np.float64)
    return x / np.sqrt(np.mean(x**2, axis=-1, keepdims=True) + 1e-6) * (1.0 + scale)


def _rope(x, positions, wavelength=10_000.0):
    # x [T, H]: rotate (first half, second half) pairs by position / wavelength^(2i/H)
    half = x.shape[-1] // 2
    out = np.empty_like(x)
    for t, position in enumerate(positions):
        for i in range(half):
            angle = position / wavelength ** (2.0 * i / x.shape[-1])
            a, b = x[t, i], x[t, i + half]
            out[t, i] = a * np.cos(angle) - b * np.sin(angle)
            out[t, i + half] = b * np.cos(angle) + a * np.sin(angle)
    return out


def _gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))


def prefix_attention(config, params, image_tokens, image_mask, text_tokens, text_mask, positions,
                     image_sizes=None, prune=None):  # fmt: skip
    """Per-layer text→image attention ``[depth, B, T_img]`` (head mean, valid-text-row mean).

    ``prune=(layer, keep)`` is FastV: after ``layer`` full layers, the ``keep`` valid image tokens
    with the most attention in layer ``layer - 1`` go on, in their order and with their original
    position ids; later layers give pruned tokens 0. Returns ``(attention, kept [B, T_img])`` then.
    """
    llm = {k: np.asarray(v, np.float64) for k, v in _flat(params["PaliGemma"]["llm"]).items()}
    width = config.prefix_expert.width
    batch, num_image = image_mask.shape
    out = np.zeros((config.depth, batch, num_image))
    kept = np.zeros((batch, num_image), bool)
    for b in range(batch):
        text = llm["embedder/input_embedding"][np.asarray(text_tokens[b])] * np.sqrt(width)
        x = np.concatenate([np.asarray(image_tokens[b], np.float64), text], axis=0)
        valid = np.concatenate([np.asarray(image_mask[b]), np.asarray(text_mask[b])])
        bias = np.zeros(len(valid))
        if image_sizes is not None:
            bias[:num_image] = np.log(np.maximum(np.asarray(image_sizes[b], np.float64), 1.0))
        ids = np.asarray(positions[b])
        slots = np.arange(num_image)  # original image slot of each image row still present
        for layer in range(config.depth):
            if prune is not None and layer == prune[0]:
                scores = np.where(np.asarray(image_mask[b]), out[layer - 1, b], -np.inf)
                slots = np.sort(np.argsort(-scores, kind="stable")[: prune[1]])
                keep = np.concatenate([slots, num_image + np.arange(len(valid) - num_image)])
                x, valid, bias, ids = x[keep], valid[keep], bias[keep], ids[keep]
            rows = np.flatnonzero(valid & (np.arange(len(valid)) >= len(slots)))
            w = {k[len("layers/") :]: v[layer] for k, v in llm.items() if k.startswith("layers/")}
            y = _rms(x, w["pre_attention_norm/scale"])
            k = _rope(y @ w["attn/kv_einsum/w"][0, 0], ids)
            v = y @ w["attn/kv_einsum/w"][1, 0]
            heads = []
            stat = np.zeros(len(valid))
            for n in range(config.prefix_expert.num_heads):
                q = _rope(y @ w["attn/q_einsum/w"][n], ids) / np.sqrt(k.shape[-1])
                logits = q @ k.T + bias[None, :]
                logits[:, ~valid] = -np.inf
                logits[~valid, :] = 0.0  # padding rows: uniform (never used)
                probs = np.exp(logits - logits.max(axis=1, keepdims=True))
                probs /= probs.sum(axis=1, keepdims=True)
                stat += probs[rows].mean(axis=0) / config.prefix_expert.num_heads
                heads.append(probs @ v @ w["attn/attn_vec_einsum/w"][n])
            out[layer, b, slots] = stat[: len(slots)]
            x = x + sum(heads)
            y = _rms(x, w["pre_ffw_norm/scale"])
            gating = w["mlp/gating_einsum"]
            x = x + (_gelu_tanh(y @ gating[0]) * (y @ gating[1])) @ w["mlp/linear"]
        kept[b, slots] = True
    kept &= np.asarray(image_mask, bool)
    return out if prune is None else (out, kept)


def _flat(tree, prefix=""):
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}/"))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def random_params(config, seed=0):
    """Random params of ``config``'s tree, drawn with NumPy (no XLA RNG compile on CPU).

    Unlike `init_params`, nothing is zero: openpi zero-initialises the adaptive norms (a fresh
    action expert ignores the prefix) and the norm scales, which would hide bugs in tests.
    """
    import functools

    import jax

    from depthcache_jax.models import init_params

    abstract = jax.eval_shape(functools.partial(init_params, config), jax.random.key(0))
    rng = np.random.default_rng(seed)

    def draw(leaf):
        std = 0.1 if leaf.ndim < 2 or leaf.shape[-2] <= 3 else leaf.shape[-2] ** -0.5
        return jax.numpy.asarray(rng.normal(0.0, std, leaf.shape), leaf.dtype)

    return jax.tree.map(draw, abstract)
