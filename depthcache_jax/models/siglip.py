"""SigLIP ViT image encoder with PaliGemma's 1152→2048 projector, as openpi's ``siglip.py``.

Parameter names follow big_vision/openpi exactly (``embedding``, ``pos_embedding``,
``Transformer/encoderblock/...`` stacked over layers, ``Transformer/encoder_norm``, ``head``), so the
tree under ``PaliGemma/img`` is the one of ``openpi-pi05-params.txt``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from depthcache_jax.models.config import SiglipConfig


class MlpBlock(nn.Module):
    """ViT MLP: Dense → tanh-GELU → Dense (``MlpBlock_0/Dense_{0,1}``)."""

    mlp_dim: int
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x):
        width = x.shape[-1]
        init = nn.initializers.xavier_uniform()
        bias_init = nn.initializers.normal(stddev=1e-6)
        x = nn.Dense(self.mlp_dim, dtype=self.dtype, kernel_init=init, bias_init=bias_init)(x)
        x = nn.gelu(x, approximate=True)
        return nn.Dense(width, dtype=self.dtype, kernel_init=init, bias_init=bias_init)(x)


class Encoder1DBlock(nn.Module):
    """Pre-norm ViT block; one scan step of ``encoderblock`` (no attention mask, as openpi)."""

    config: SiglipConfig
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x, _):
        y = nn.LayerNorm(epsilon=1e-6, dtype=self.dtype)(x)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.config.num_heads,
            kernel_init=nn.initializers.xavier_uniform(),
            deterministic=True,
            dtype=self.dtype,
        )(y, y)
        x = x + y
        y = nn.LayerNorm(epsilon=1e-6, dtype=self.dtype)(x)
        y = MlpBlock(self.config.mlp_dim, self.dtype)(y)
        return x + y, None


class Transformer(nn.Module):
    """The stacked encoder blocks (``nn.scan``, leading layer dim) and the final LayerNorm."""

    config: SiglipConfig
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x):
        blocks = nn.scan(
            Encoder1DBlock,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            length=self.config.depth,
        )
        x, _ = blocks(self.config, self.dtype, name="encoderblock")(x, None)
        return nn.LayerNorm(epsilon=1e-6, name="encoder_norm", dtype=self.dtype)(x)


def stem_conv(x: Float[Array, "b h w c"], kernel, bias) -> Float[Array, "b h2 w2 c2"]:
    """One layer of the convolutional stem (`SiglipConfig.stem`): a 3×3 conv with stride 2 and
    one pixel of zero padding on each side (``h2 = ceil(h / 2)``), plus bias, then tanh-GELU.

    Shared by both runtimes (the stem is not openpi's; ``tests/test_models_fast.py`` checks it
    against a NumPy convolution written out). ``kernel`` is ``[3, 3, c, c2]`` (HWIO).
    """
    y = jax.lax.conv_general_dilated(
        x, kernel, (2, 2), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return nn.gelu(y + bias, approximate=True)


class StemConv(nn.Module):
    """`stem_conv` with its params (``kernel [3, 3, c, features]``, ``bias``) in float32."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (3, 3, x.shape[-1], self.features)
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return stem_conv(x, kernel, bias)


class Siglip(nn.Module):
    """Images ``[B, S, S, 3]`` in [-1, 1] at the model resolution → tokens ``[B, N, out_width]``.

    The optional conv stem (`SiglipConfig.stem`), the patch conv and the learned position
    embedding run in float32 and the blocks in ``dtype``,
    as openpi does. ``out_width`` is the LLM width (``head`` is PaliGemma's projector).
    """

    config: SiglipConfig
    out_width: int
    dtype: jnp.dtype = jnp.bfloat16

    @nn.compact
    def __call__(self, images: Float[Array, "b s s 3"]) -> Float[Array, "b n d"]:
        cfg = self.config
        patch = cfg.embed_patch
        x = images.astype(jnp.float32)
        for index, features in enumerate(cfg.stem):
            x = StemConv(features, name=f"stem_{index}")(x)
        x = nn.Conv(
            cfg.width,
            (patch, patch),
            strides=(patch, patch),
            padding="VALID",
            name="embedding",
            dtype=jnp.float32,
        )(x)
        batch, rows, cols, width = x.shape
        x = x.reshape(batch, rows * cols, width)
        posemb = self.param(
            "pos_embedding",
            nn.initializers.normal(stddev=1 / jnp.sqrt(width)),
            (1, rows * cols, width),
        )
        x = (x + posemb).astype(self.dtype)
        x = Transformer(cfg, self.dtype, name="Transformer")(x)
        return nn.Dense(self.out_width, name="head", dtype=self.dtype)(x)


def check_images(config: SiglipConfig, images: jax.Array, name: str = "images") -> None:
    """Raises a ValueError naming ``name`` unless ``images`` is ``[B, S, S, 3]`` at the model size."""
    size = config.image_size
    if images.ndim != 4 or images.shape[1:] != (size, size, 3):
        raise ValueError(f"{name}: expected shape (B, {size}, {size}, 3), got {images.shape}")
