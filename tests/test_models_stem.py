"""The convolutional SigLIP stem (`SiglipConfig.stem`) and the CPU policy preset that uses it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from depthcache_jax import models
from depthcache_jax.models.config import SiglipConfig
from depthcache_jax.models.siglip import stem_conv

STEM = models.get_config("tiny").replace(
    name="tiny_stem",
    vision=SiglipConfig(width=64, depth=2, mlp_dim=128, num_heads=4, patch_size=8, image_size=32,
                        stem=(8, 16)),
)  # fmt: skip


def numpy_stem_conv(x, kernel, bias):
    """3×3, stride 2, one pixel of zero padding, then tanh-GELU, written out window by window."""
    batch, height, width, _ = x.shape
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    rows, cols = (height + 1) // 2, (width + 1) // 2
    out = np.zeros((batch, rows, cols, kernel.shape[-1]), np.float64)
    for i in range(rows):
        for j in range(cols):
            window = padded[:, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3, :]
            out[:, i, j] = np.einsum("bhwc,hwco->bo", window, kernel)
    y = out + bias
    return 0.5 * y * (1 + np.tanh(np.sqrt(2 / np.pi) * (y + 0.044715 * y**3)))


@pytest.fixture(scope="module")
def params():
    return models.init_params(STEM, jax.random.key(0))


def test_stem_conv_matches_a_numpy_convolution():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 9, 8, 3)).astype(np.float32)  # odd height: the padding shows
    kernel = rng.normal(size=(3, 3, 3, 5)).astype(np.float32)
    bias = rng.normal(size=(5,)).astype(np.float32)
    ours = jax.jit(stem_conv)(x, kernel, bias)
    assert ours.shape == (2, 5, 4, 5)
    np.testing.assert_allclose(ours, numpy_stem_conv(x, kernel, bias), rtol=1e-5, atol=1e-5)


def test_stem_params_sit_beside_openpi_keys(params):
    img = params["PaliGemma"]["img"]
    assert img["stem_0"]["kernel"].shape == (3, 3, 3, 8)
    assert img["stem_1"]["kernel"].shape == (3, 3, 8, 16)
    # after two stride-2 convs, the patch embedding patchifies the remaining 2×2 over 16 channels
    assert img["embedding"]["kernel"].shape == (2, 2, 16, 64)
    assert img["pos_embedding"].shape == (1, 16, 64)  # the 4×4 grid of the config is unchanged


def test_fast_encode_matches_reference_with_stem(params):
    rng = np.random.default_rng(1)
    images = {n: rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8) for n in STEM.cameras}
    reference = models.encode_images(STEM.replace(runtime="reference"), params, images)
    runtime = models.prepare_params(STEM, params)
    for given in (params, runtime):
        for ours, theirs in zip(models.encode_images(STEM, given, images), reference, strict=True):
            assert ours.shape == theirs.shape == (2, 16, STEM.width)
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-5)


def test_stem_reads_the_pixels_through_its_first_conv(params):
    """Zeroing stem_0 makes every image encode alike: the stem is on the path, not beside it."""
    rng = np.random.default_rng(2)
    images = {n: rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8) for n in STEM.cameras}
    img = dict(params["PaliGemma"]["img"])
    img["stem_0"] = jax.tree.map(jnp.zeros_like, img["stem_0"])
    blind = dict(params, PaliGemma=dict(params["PaliGemma"], img=img))
    tokens = models.encode_images(STEM, blind, images)[0]
    np.testing.assert_allclose(tokens[0], tokens[1], atol=1e-6)
    seeing = models.encode_images(STEM, params, images)[0]
    assert float(jnp.abs(seeing[0] - seeing[1]).max()) > 1e-3


def test_stem_checkpoint_round_trip(params, tmp_path):
    models.save_params(tmp_path / "ckpt", params)
    loaded = models.load_openpi_params(tmp_path / "ckpt", STEM)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)


def test_stem_needs_a_patch_divisible_by_its_strides():
    with pytest.raises(
        ValueError, match="patch_size 6 is not a multiple of 2\\*\\*len\\(stem\\) = 4"
    ):
        STEM.replace(vision=SiglipConfig(64, 1, 128, 4, patch_size=6, image_size=36, stem=(8, 8)))


def test_policy_cpu_preset_keeps_pi05s_grid_on_two_cameras():
    config = models.get_config("policy_cpu")
    assert config.vision.grid == 16 and config.tokens_per_camera == 256
    assert config.cameras == ("base_0_rgb", "left_wrist_0_rgb")
    assert config.vision.embed_patch == 1  # 64 px / 16 patches = 4 = the stem's two strides
    assert config.dtype == "float32" and config.action_horizon == 10
    shapes = jax.eval_shape(lambda: models.init_params(config, jax.random.key(0)))
    count = sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(shapes))
    assert 150_000 < count < 400_000, count  # small enough for an update in ~0.3 s on 2 cores
