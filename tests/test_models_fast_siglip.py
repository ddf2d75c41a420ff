"""The fast runtime's SigLIP against the linen one where the MLP's pre-activations are O(1).

On the suite's random params the MLP inputs are small, where the tanh and the exact gelu agree to
1e-4; scaling the first MLP kernel up makes the activation's form matter (SigLIP uses the tanh
approximation, flax's default), so a changed gelu fails here.
"""

import jax
import jax.numpy as jnp
import numpy as np
from models_reference import random_params

from depthcache_jax import models

FAST = models.get_config("tiny")
REFERENCE = FAST.replace(runtime="reference")


def test_siglip_matches_the_reference_with_large_mlp_inputs():
    params = random_params(FAST, seed=4)
    blocks = params["PaliGemma"]["img"]["Transformer"]["encoderblock"]
    mlp = blocks["MlpBlock_0"]["Dense_0"]
    mlp["kernel"] = mlp["kernel"] * 8.0
    images = {"base_0_rgb": np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), np.uint8)}
    ours = models.encode_images(FAST, params, images)[0]
    reference = models.encode_images(REFERENCE, params, images)[0]
    scale = float(jnp.abs(reference).max())
    np.testing.assert_allclose(ours, reference, rtol=0, atol=2e-5 * scale)
    # the check can fail: the exact gelu in the reference's place moves the tokens more than that
    exact = jax.nn.gelu(jnp.linspace(-3, 3, 61), approximate=False)
    tanh = jax.nn.gelu(jnp.linspace(-3, 3, 61), approximate=True)
    assert float(jnp.abs(exact - tanh).max()) > 1e-4
