"""The fast runtime in bfloat16 against the reference runtime in bfloat16, tight enough to see a
missing cast.

Both runtimes place every cast where openpi does (heads and the time MLP in f32, the adaRMS
modulation ``Dense`` in bf16 on the bf16-rounded condition, probabilities cast to bf16 before
the value product), so in bf16 they differ only by the order of float operations. Measured on
this batch (8 examples, params seed 3; jax 0.10, CPU): the actions differ by 0.0074 at most,
0.139 % of their largest magnitude (5.3), the attention by 1.4e-4; the reference's own bf16
against f32 gap is 0.0157. The tolerance is 0.18 % of the action scale. Planted by hand in a
scratch copy, the modulation computed without its bf16 cast gave 0.238 %, and the heads computed
in the weights' bf16 dtype 0.264 %: each fails it (probabilities left in f32 before the value
product gave 0.150 %, within bf16 noise: not caught here). The modulation and head tests below
catch the first two exactly, whatever the tolerance.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from models_reference import random_params

from depthcache_jax import models
from depthcache_jax.models import common as shared  # the helpers both runtimes share
from depthcache_jax.models import fast, gemma

FAST = models.get_config("tiny").replace(dtype="bfloat16")
REFERENCE = FAST.replace(runtime="reference")
BATCH, TEXT_LEN = 8, 16
ACTIONS_TOLERANCE = 0.0018  # × the largest |action|; see the module docstring


@pytest.fixture(scope="module")
def params():
    return jax.tree.map(lambda x: x.astype(jnp.bfloat16), random_params(FAST, seed=3))


@pytest.fixture(scope="module")
def batch(params):
    rng = np.random.default_rng(0)
    images = {n: rng.integers(0, 256, (BATCH, 24, 40, 3), dtype=np.uint8) for n in FAST.cameras}
    f32 = jax.tree.map(lambda x: x.astype(jnp.float32), params)
    tokens = models.encode_images(REFERENCE.replace(dtype="float32"), f32, images)
    image_tokens, image_mask = models.concat_cameras(
        tokens, jnp.asarray([[True, True, True], [True, True, False]] * (BATCH // 2))
    )
    text_tokens = np.zeros((BATCH, TEXT_LEN), np.int32)
    text_mask = np.zeros((BATCH, TEXT_LEN), bool)
    for b, count in enumerate((9, 13) * (BATCH // 2)):
        text_tokens[b, :count] = rng.integers(1, FAST.vocab_size, count)
        text_mask[b, :count] = True
    noise = rng.normal(size=(BATCH, FAST.action_horizon, FAST.action_dim)).astype(np.float32)
    inputs = (image_tokens, image_mask, None, jnp.asarray(text_tokens), jnp.asarray(text_mask))
    return inputs, jnp.asarray(noise)


def test_bf16_actions_and_attention_match_the_reference_tightly(params, batch):
    batch, noise = batch
    key = jax.random.key(0)
    reference = models.sample_actions(REFERENCE, params, *batch, key, noise=noise)
    ours = models.sample_actions(
        FAST, models.prepare_params(FAST, params), *batch, key, noise=noise
    )
    assert ours[0].dtype == jnp.float32 and ours[1].dtype == jnp.float32
    scale = float(np.abs(reference[0]).max())
    gap = float(np.abs(ours[0] - reference[0]).max())
    assert gap <= ACTIONS_TOLERANCE * scale, (gap, scale)
    np.testing.assert_allclose(ours[1], reference[1], rtol=0, atol=2e-4)


def test_bf16_modulations_are_the_reference_dense_on_the_bf16_condition(params):
    """Every Euler step's adaRMS modulation: bf16, and the reference's value."""
    runtime = models.prepare_params(FAST, params)
    mod_attn, mod_ffw, mod_final = fast.modulations(FAST, runtime)
    assert mod_attn.dtype == mod_ffw.dtype == mod_final.dtype == jnp.bfloat16
    times = shared.euler_times(FAST.num_steps)
    from depthcache_jax.models import pi05

    cond = pi05._time_condition(REFERENCE, params, jnp.asarray(times))  # f32, as openpi
    assert cond.dtype == jnp.float32
    layers = params["PaliGemma"]["llm"]["layers"]
    for name, got in (("pre_attention_norm_1", mod_attn), ("pre_ffw_norm_1", mod_ffw)):
        for layer in range(FAST.depth):
            dense = jax.tree.map(lambda p, layer=layer: p[layer], layers[name])
            x = jnp.ones((len(times), 1, FAST.action_expert.width), jnp.bfloat16)
            _, gate = gemma.AdaRMSNorm().apply({"params": dense}, x, cond)
            kernel, bias = dense["Dense_0"]["kernel"], dense["Dense_0"]["bias"]
            want = cond.astype(jnp.bfloat16) @ kernel + bias
            np.testing.assert_array_equal(got[:, layer], want)
            np.testing.assert_array_equal(jnp.split(got[:, layer], 3, -1)[2], gate[:, 0])


def test_bf16_heads_compute_in_float32_from_a_float32_input(params):
    """``action_in_proj`` and the time MLP promote bf16 weights to the f32 input, as openpi."""
    x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 3, FAST.action_dim)), jnp.float32)
    head = params["action_in_proj"]
    out = fast._dense(head, x)
    assert out.dtype == jnp.float32
    want = np.asarray(x, np.float64) @ np.asarray(head["kernel"], np.float64) + np.asarray(
        head["bias"], np.float64
    )
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5)
