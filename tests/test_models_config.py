"""Model configs: the full pi05 tree equals openpi's listing; tiny has the same keys."""

import math
import pathlib

import pytest

from depthcache_jax import models
from depthcache_jax.models.checkpoint import expected_shapes

LISTING = pathlib.Path(__file__).parent / "data" / "openpi-pi05-params.txt"


def _listing() -> dict[str, tuple[int, ...]]:
    shapes = {}
    for line in LISTING.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        path, shape, dtype = line.split("\t")
        assert dtype == "float32"
        shapes[path] = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
    return shapes


def test_pi05_tree_equals_openpi_listing():
    expected = _listing()
    actual = expected_shapes(models.get_config("pi05"))
    assert sorted(actual) == sorted(expected), set(actual) ^ set(expected)
    for path, shape in expected.items():
        assert actual[path] == shape, f"{path}: listing {shape}, model {actual[path]}"
    assert sum(math.prod(s) for s in actual.values()) == 3_353_433_872


def test_tiny_has_the_same_tree_keys():
    assert sorted(expected_shapes(models.get_config("tiny"))) == sorted(_listing())


def test_config_files_and_presets():
    from configs import pi05, tiny

    assert pi05.get_config() == models.get_config("pi05")
    assert pi05.get_config("libero").action_horizon == 10
    assert tiny.get_config() == models.get_config("tiny")
    assert tiny.get_config("bf16").dtype == "bfloat16"
    tiny_config = models.get_config("tiny")
    assert tiny_config.vocab_size >= models.BuiltinTokenizer().vocab_size
    assert tiny_config.num_image_tokens == 3 * 16
    assert hash(tiny_config) == hash(models.get_config("tiny"))
    with pytest.raises(KeyError, match="unknown model config"):
        models.get_config("pi0")


def test_experts_must_share_attention_shape():
    config = models.get_config("tiny")
    bad = models.GemmaConfig(
        width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16
    )
    with pytest.raises(ValueError, match="num_heads"):
        config.replace(action_expert=bad)


def test_pi05_traces_end_to_end_abstractly():
    """encode_images and sample_actions (plain, FastV) trace at full size, nothing allocated."""
    import functools

    import jax
    import jax.numpy as jnp

    config = models.get_config("pi05_libero")
    key = jax.random.key(0)
    params = jax.eval_shape(functools.partial(models.init_params, config), key)
    params = jax.tree.map(lambda p: jax.ShapeDtypeStruct(p.shape, jnp.bfloat16), params)
    images = {name: jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.uint8) for name in config.cameras}
    tokens = jax.eval_shape(functools.partial(models.encode_images, config), params, images)
    assert [t.shape for t in tokens] == [(1, 256, 2048)] * 3
    assert tokens[0].dtype == jnp.bfloat16
    spec = jax.ShapeDtypeStruct
    args = (
        spec((1, 300, 2048), jnp.bfloat16), spec((1, 300), jnp.bool_), spec((1, 300), jnp.int32),
        spec((1, 200), jnp.int32), spec((1, 200), jnp.bool_), key,
    )  # fmt: skip
    sample = functools.partial(models.sample_actions, config)
    actions, attention = jax.eval_shape(sample, params, *args)
    assert actions.shape == (1, 10, 32) and attention.shape == (1, 300)
    pruned = jax.eval_shape(
        functools.partial(sample, prune=models.FastVPrune(layer=2, keep=150)), params, *args
    )
    assert pruned[2].shape == (1, 300)
