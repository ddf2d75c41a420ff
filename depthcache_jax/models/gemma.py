"""The two-expert Gemma of pi0.5: joint attention over a prefix expert and an action expert.

Follows openpi's ``gemma.py`` (names, shapes, control flow); the tree under ``PaliGemma/llm`` is the
one of ``openpi-pi05-params.txt``:

- ``embedder/input_embedding`` ``[V, W0]``; text embeddings are scaled by ``sqrt(W0)``.
- ``layers/...`` stacked over depth by ``nn.scan``. Per layer, each expert ``i`` has its own
  ``q_einsum``, ``kv_einsum`` (index 0 is K, 1 is V), ``attn_vec_einsum``, GeGLU ``mlp`` and norms;
  expert 1's names carry the suffix ``_1``. The q, k, v of all present experts are concatenated
  along the sequence into one attention (one fp32 softmax), then split back per expert.
- Expert 0 norms are ``rms(x)·(1 + scale)`` (eps 1e-6, fp32); expert 1 norms are pi0.5's adaptive
  RMSNorm: a zero-initialised ``Dense_0`` of the time condition gives (scale, shift, gate),
  ``y = rms(x)(1 + scale) + shift`` and the residual adds ``sublayer(y)·gate``.
- RoPE: split-half rotation, timescale ``wavelength^(2i/head_dim)``, fp32, on q and k; then q is
  scaled by ``head_dim^-0.5``. K is returned (for the cache) after RoPE. No soft-capping.

An expert whose input is ``None`` is skipped (its params are not touched), exactly how openpi runs
the prefix pass (expert 0 only) and the suffix passes (expert 1 only, attending to cached K/V).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from depthcache_jax.models.config import GemmaConfig, ModelConfig

# openpi's masked-logit value (finite, so an all-masked padding row gives a uniform softmax, no NaN).
BIG_NEG = -2.3819763e38


def _fan_in_normal(fan_in_axes: Sequence[int]):
    """Normal init with std 1/sqrt(fan_in), fan_in the product of ``fan_in_axes`` (LeCun-like)."""

    def init(key, shape, dtype=jnp.float32):
        fan_in = math.prod(shape[axis] for axis in fan_in_axes)
        return jax.random.normal(key, shape, dtype) / math.sqrt(fan_in)

    return init


class Einsum(nn.Module):
    """A weight ``w`` of ``shape`` contracted with the input by an einsum (openpi's ``Einsum``)."""

    shape: tuple[int, ...]
    fan_in_axes: tuple[int, ...]
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, equation: str, x: jax.Array) -> jax.Array:
        weight = self.param("w", _fan_in_normal(self.fan_in_axes), self.shape)
        return jnp.einsum(equation, x, weight.astype(self.dtype))


class RMSNorm(nn.Module):
    """Expert-0 norm ``rms(x)·(1 + scale)`` in fp32 (``scale`` zero-initialised); gate is None."""

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array | None = None):
        del cond
        scale = self.param("scale", nn.initializers.zeros_init(), (x.shape[-1],))
        normed = _rms(x)
        return (normed * (1.0 + scale)).astype(x.dtype), None


class AdaRMSNorm(nn.Module):
    """pi0.5's adaptive norm: ``Dense_0(cond)`` → (scale, shift, gate), zero-initialised.

    Returns ``(rms(x)·(1 + scale) + shift, gate)``; ``cond`` is ``[B, C]``, broadcast over tokens.
    As in openpi, the modulation ``Dense`` runs in ``x``'s dtype (bf16 at inference: the f32 time
    condition is rounded to bf16 first); the scale-and-shift itself is computed in f32.
    """

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array | None):
        if cond is None:
            raise ValueError("AdaRMSNorm: the action expert needs the time condition `cond`")
        width = x.shape[-1]
        modulation = nn.Dense(
            3 * width,
            kernel_init=nn.initializers.zeros_init(),
            bias_init=nn.initializers.zeros_init(),
            dtype=x.dtype,
            name="Dense_0",
        )(cond)
        scale, shift, gate = jnp.split(modulation[:, None, :], 3, axis=-1)
        normed = _rms(x) * (1.0 + scale) + shift
        return normed.astype(x.dtype), gate.astype(x.dtype)


def _rms(x: jax.Array) -> jax.Array:
    x = x.astype(jnp.float32)
    variance = jnp.mean(jnp.square(x), axis=-1, keepdims=True)
    return x * jax.lax.rsqrt(variance + 1e-6)


def _norm(index: int, name: str) -> nn.Module:
    """Expert 0 gets the plain RMSNorm, expert 1 the adaptive one (names ``name``/``name_1``)."""
    return RMSNorm(name=name) if index == 0 else AdaRMSNorm(name=f"{name}_{index}")


def _suffix(index: int) -> str:
    return "" if index == 0 else f"_{index}"


def apply_rope(x: jax.Array, positions: jax.Array, max_wavelength: float) -> jax.Array:
    """Split-half RoPE on ``x`` ``[B, T, N, H]`` at integer ``positions`` ``[B, T]`` (fp32 inside)."""
    half = x.shape[-1] // 2
    exponents = (2.0 / x.shape[-1]) * jnp.arange(half, dtype=jnp.float32)
    timescale = max_wavelength**exponents
    radians = positions.astype(jnp.float32)[..., None, None] / timescale
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    first, second = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    rotated = jnp.concatenate([first * cos - second * sin, second * cos + first * sin], axis=-1)
    return rotated.astype(x.dtype)


class FeedForward(nn.Module):
    """GeGLU: ``gelu_tanh(x·G[0]) * (x·G[1])`` then ``·linear`` (params ``gating_einsum``, ``linear``)."""

    config: GemmaConfig
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x):
        width, hidden = self.config.width, self.config.mlp_dim
        gating = self.param("gating_einsum", _fan_in_normal((1,)), (2, width, hidden))
        linear = self.param("linear", _fan_in_normal((0,)), (hidden, width))
        gating = gating.astype(self.dtype)
        activations = nn.gelu(x @ gating[0], approximate=True) * (x @ gating[1])
        return activations @ linear.astype(self.dtype)


def _grouped_attention(q, k, v, attn_mask, key_bias, query_weight):
    """Grouped-query attention of scaled ``q [B, T, N, H]`` over ``k, v [B, S, K, H]``.

    Returns ``(encoded [B, T, N, H], stat)``: ``stat`` is `Attention`'s query-weighted mean of
    the probabilities over heads (``[B, S]``), or None without ``query_weight``.
    """
    batch, length, heads, head_dim = q.shape
    kv_heads = k.shape[2]
    q = q.reshape(batch, length, kv_heads, heads // kv_heads, head_dim)
    logits = jnp.einsum("btkgh,bskh->bkgts", q, k, preferred_element_type=jnp.float32)
    if key_bias is not None:
        logits = logits + key_bias[:, None, None, None, :].astype(jnp.float32)
    logits = jnp.where(attn_mask[:, None, None, :, :], logits, BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1)
    stat = None
    if query_weight is not None:
        stat = jnp.einsum("bkgts,bt->bs", probs, query_weight.astype(jnp.float32)) / heads
    encoded = jnp.einsum("bkgts,bskh->btkgh", probs.astype(v.dtype), v)
    return encoded.reshape(batch, length, heads, head_dim), stat


class Attention(nn.Module):
    """Joint multi-query attention over the concatenated tokens of the present experts.

    Returns per-expert outputs, this call's ``(k, v)`` ``[B, T, K, H]`` (after RoPE, for a cache)
    and, when ``query_weight`` is given, the statistic
    ``stat[b, s] = Σ_t query_weight[b, t] · mean_heads probs[b, :, t, s]`` (``[B, S]``, fp32),
    reduced inside the layer so the probabilities never leave it.
    """

    configs: tuple[GemmaConfig, ...]
    dtype: jnp.dtype
    rope_max_wavelength: float

    @nn.compact
    def __call__(self, xs, positions, attn_mask, key_bias, query_weight, cache):
        queries, keys, values, lengths = [], [], [], []
        for index, (cfg, x) in enumerate(zip(self.configs, xs)):
            if x is None:
                continue
            suffix = _suffix(index)
            heads, kv_heads, head_dim, width = (
                cfg.num_heads,
                cfg.num_kv_heads,
                cfg.head_dim,
                cfg.width,
            )
            q_einsum = Einsum((heads, width, head_dim), (1,), self.dtype, name=f"q_einsum{suffix}")
            kv_einsum = Einsum(
                (2, kv_heads, width, head_dim), (2,), self.dtype, name=f"kv_einsum{suffix}"
            )
            queries.append(q_einsum("btd,ndh->btnh", x))
            key, value = kv_einsum("bsd,ckdh->cbskh", x)
            keys.append(key)
            values.append(value)
            lengths.append(x.shape[1])
        q = jnp.concatenate(queries, axis=1)
        k = jnp.concatenate(keys, axis=1)
        v = jnp.concatenate(values, axis=1)
        q = apply_rope(q, positions, self.rope_max_wavelength)
        k = apply_rope(k, positions, self.rope_max_wavelength)
        head_dim = self.configs[0].head_dim
        q = q * jnp.asarray(head_dim**-0.5, q.dtype)
        new_kv = (k, v)
        if cache is not None:
            k = jnp.concatenate([cache[0].astype(k.dtype), k], axis=1)
            v = jnp.concatenate([cache[1].astype(v.dtype), v], axis=1)

        encoded, stat = _grouped_attention(q, k, v, attn_mask, key_bias, query_weight)

        outputs, start = [], 0
        present = [index for index, x in enumerate(xs) if x is not None]
        for index, size in zip(present, lengths):
            cfg = self.configs[index]
            out_einsum = Einsum(
                (cfg.num_heads, cfg.head_dim, cfg.width),
                (0, 1),
                self.dtype,
                name=f"attn_vec_einsum{_suffix(index)}",
            )
            outputs.append(out_einsum("btnh,nhd->btd", encoded[:, start : start + size]))
            start += size
        it = iter(outputs)
        return tuple(None if x is None else next(it) for x in xs), new_kv, stat


class Block(nn.Module):
    """One Gemma layer for all present experts: norm → joint attention → gated residual → norm →
    GeGLU → gated residual. One scan step; see `Gemma.run_layers` for the arguments."""

    configs: tuple[GemmaConfig, ...]
    dtype: jnp.dtype
    rope_max_wavelength: float

    @nn.compact
    def __call__(self, xs, positions, attn_mask, key_bias, cond, query_weight, cache):
        normed, gates = [], []
        for index, x in enumerate(xs):
            if x is None:
                normed.append(None)
                gates.append(None)
                continue
            y, gate = _norm(index, "pre_attention_norm")(x, cond)
            normed.append(y)
            gates.append(gate)
        outs, new_kv, stat = Attention(
            self.configs, self.dtype, self.rope_max_wavelength, name="attn"
        )(tuple(normed), positions, attn_mask, key_bias, query_weight, cache)
        xs = tuple(
            None if x is None else _gated_residual(x, out, gate)
            for x, out, gate in zip(xs, outs, gates)
        )
        result = []
        for index, x in enumerate(xs):
            if x is None:
                result.append(None)
                continue
            y, gate = _norm(index, "pre_ffw_norm")(x, cond)
            y = FeedForward(self.configs[index], self.dtype, name=f"mlp{_suffix(index)}")(y)
            result.append(_gated_residual(x, y, gate))
        return tuple(result), (new_kv, stat)


def _gated_residual(x, y, gate):
    return x + (y if gate is None else y * gate)


class Embedder(nn.Module):
    """Token embedding table ``input_embedding`` ``[V, W0]``; lookups are scaled by sqrt(W0)."""

    vocab_size: int
    width: int
    dtype: jnp.dtype

    def setup(self):
        self.input_embedding = self.param(
            "input_embedding", nn.initializers.normal(stddev=1.0), (self.vocab_size, self.width)
        )

    def __call__(self, tokens: jax.Array) -> jax.Array:
        return embed_tokens(self.input_embedding, tokens, self.dtype)


def embed_tokens(table: jax.Array, tokens: jax.Array, dtype: jnp.dtype) -> jax.Array:
    """openpi's ``embed``: look up, scale by sqrt(W0) in the table's dtype, then cast to ``dtype``."""
    embedded = jnp.take(table, tokens, axis=0)
    scale = jnp.sqrt(jnp.asarray(table.shape[-1], jnp.float32)).astype(embedded.dtype)
    return (embedded * scale).astype(dtype)


class Gemma(nn.Module):
    """The ``llm`` module: embedder, ``depth`` stacked layers and the per-expert final norms.

    ``layers`` is an ``nn.scan`` over `Block` (params stacked on a leading ``depth`` axis, as
    openpi's tree). FastV's split runs `Block` itself over index ranges (see ``pi05._run_layers``).
    """

    config: ModelConfig
    depth: int

    def setup(self):
        dtype = jnp.dtype(self.config.dtype)
        configs = (self.config.prefix_expert, self.config.action_expert)
        self.embedder = Embedder(self.config.vocab_size, configs[0].width, dtype)
        self.layers = nn.scan(
            Block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(nn.broadcast,) * 5 + (0,),
            length=self.depth,
        )(configs, dtype, self.config.rope_max_wavelength)
        self.final_norm = RMSNorm()
        self.final_norm_1 = AdaRMSNorm()

    def embed(self, tokens: jax.Array) -> jax.Array:
        """Text tokens ``[B, L]`` int → ``[B, L, W0]`` scaled embeddings in the compute dtype."""
        return self.embedder(tokens)

    def run_layers(self, xs, positions, attn_mask, key_bias, cond, query_weight, cache):
        """Runs the stacked layers (no final norm).

        Args:
          xs: per-expert hidden states ``(x0 [B, T0, W0] | None, x1 [B, T1, W1] | None)``.
          positions: ``[B, T]`` int RoPE positions of the present tokens (T = T0 + T1, in order).
          attn_mask: ``[B, T, S]`` bool, query t may attend key s; S = cache length + T.
          key_bias: ``[B, S]`` additive logit bias per key (proportional attention) or None.
          cond: ``[B, W1]`` time condition of the action expert's adaptive norms, or None.
          query_weight: ``[B, T]`` weights of query rows for the attention statistic, or None.
          cache: per-layer ``(k, v)`` ``[depth, B, S - T, K, H]`` read-only prefix cache, or None.

        Returns:
          ``(xs, (kv, stat))``: updated hidden states; this call's K/V ``[depth, B, T, K, H]``;
          the statistic ``[depth, B, S]`` (None without ``query_weight``).
        """
        return self.layers(xs, positions, attn_mask, key_bias, cond, query_weight, cache)

    def final(self, xs, cond):
        """Per-expert final norms (expert 1 adaptive, no gate)."""
        out0 = None if xs[0] is None else self.final_norm(xs[0])[0]
        out1 = None if xs[1] is None else self.final_norm_1(xs[1], cond)[0]
        return out0, out1

    def init_all(self, text_tokens, suffix, cond):
        """Touches every parameter (for `init`): both experts jointly, then both final norms."""
        prefix = self.embed(text_tokens)
        batch, length = text_tokens.shape
        total = length + suffix.shape[1]
        positions = jnp.broadcast_to(jnp.arange(total), (batch, total))
        mask = jnp.ones((batch, total, total), bool)
        xs, _ = self.run_layers((prefix, suffix), positions, mask, None, cond, None, None)
        return self.final(xs, cond)
