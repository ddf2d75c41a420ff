"""FastV in the reference runtime (the linen modules): which layer's attention ranks the image
tokens, and the position ids the kept tokens carry after the prune.

Since the default runtime became ``fast``, `test_models_pi05`'s FastV tests run the fast runtime;
these pin the reference runtime's own path (`pi05._prefix_pass`'s split scan) against the NumPy
reference `models_reference.prefix_attention`, and the two runtimes against each other.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from models_reference import prefix_attention, random_params

from depthcache_jax import models

TINY = models.get_config("tiny")
REFERENCE = TINY.replace(
    name="tiny-depth3",
    runtime="reference",
    prefix_expert=dataclasses.replace(TINY.prefix_expert, depth=3),
    action_expert=dataclasses.replace(TINY.action_expert, depth=3),
)
FAST = REFERENCE.replace(runtime="fast")
BATCH, TEXT_LEN, KEEP = 2, 12, 20
N = 3 * TINY.tokens_per_camera


@pytest.fixture(scope="module")
def inputs():
    """32 of 48 image tokens valid, scattered, with gapped position ids (a compressor's output)."""
    rng = np.random.default_rng(8)
    params = random_params(REFERENCE, seed=3)
    mask = np.zeros((BATCH, N), bool)
    for b in range(BATCH):
        mask[b, rng.choice(N, 32, replace=False)] = True
    text_tokens = np.zeros((BATCH, TEXT_LEN), np.int32)
    text_mask = np.zeros((BATCH, TEXT_LEN), bool)
    for b, count in enumerate((7, 12)):
        text_tokens[b, :count] = rng.integers(1, TINY.vocab_size, count)
        text_mask[b, :count] = True
    ids = np.broadcast_to(np.arange(N, dtype=np.int32) * 3 + 1, (BATCH, N))
    return dict(
        params=params,
        image_tokens=jnp.asarray(rng.normal(size=(BATCH, N, TINY.width)), jnp.float32),
        image_mask=jnp.asarray(mask),
        ids=jnp.asarray(ids),
        text_tokens=jnp.asarray(text_tokens),
        text_mask=jnp.asarray(text_mask),
        noise=jnp.asarray(
            rng.normal(size=(BATCH, TINY.action_horizon, TINY.action_dim)), jnp.float32
        ),
    )


def _sample(config, b, **kwargs):
    return models.sample_actions(
        config, b["params"], b["image_tokens"], b["image_mask"], b["ids"], b["text_tokens"],
        b["text_mask"], jax.random.key(0), noise=b["noise"], **kwargs,
    )  # fmt: skip


def _reference(b, prune=None):
    positions = np.asarray(models.prefix_positions(b["image_mask"], b["text_mask"], b["ids"])[0])
    return prefix_attention(
        REFERENCE, b["params"], b["image_tokens"], np.asarray(b["image_mask"]), b["text_tokens"],
        np.asarray(b["text_mask"]), positions, prune=prune,
    )  # fmt: skip


@pytest.mark.parametrize("layer", [1, 2])
def test_reference_fastv_ranks_by_the_last_full_layer_and_keeps_position_ids(inputs, layer):
    prune = models.FastVPrune(layer=layer, keep=KEEP)
    _, attention, kept = _sample(REFERENCE, inputs, prune=prune)
    want_attention, want_kept = _reference(inputs, prune=(layer, KEEP))
    np.testing.assert_array_equal(kept, want_kept)
    assert np.asarray(kept).sum(axis=1).tolist() == [KEEP, KEEP]
    # the layers after the cut see the kept tokens at their original (gapped) position ids: the
    # mean over all layers is the reference's, which a renumbering of the kept tokens changes
    np.testing.assert_allclose(attention, want_attention.mean(axis=0), rtol=1e-4, atol=1e-6)
    # ranked by any other layer (of the unpruned pass), another set would be kept here
    unpruned = _reference(inputs)
    for other_layer in set(range(REFERENCE.depth)) - {layer - 1}:
        scores = np.where(np.asarray(inputs["image_mask"]), unpruned[other_layer], -np.inf)
        other = np.argsort(-scores, axis=1, kind="stable")[:, :KEEP]
        assert any(set(other[b]) != set(np.flatnonzero(want_kept[b])) for b in range(BATCH))


def test_reference_fastv_actions_equal_the_fast_runtimes(inputs):
    prune = models.FastVPrune(layer=2, keep=KEEP)
    reference = _sample(REFERENCE, inputs, prune=prune)
    fast = _sample(FAST, inputs, prune=prune)
    np.testing.assert_array_equal(reference[2], fast[2])
    np.testing.assert_allclose(reference[0], fast[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(reference[1], fast[1], rtol=1e-5, atol=1e-7)
    unpruned = _sample(REFERENCE, inputs)
    assert np.abs(np.asarray(reference[0]) - np.asarray(unpruned[0])).max() > 1e-4


def test_reference_fastv_keeping_every_valid_token_is_the_unpruned_pass(inputs):
    actions, attention = _sample(REFERENCE, inputs)
    pruned, pruned_attention, kept = _sample(
        REFERENCE, inputs, prune=models.FastVPrune(layer=1, keep=32)
    )
    np.testing.assert_array_equal(kept, inputs["image_mask"])
    np.testing.assert_allclose(pruned, actions, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pruned_attention, attention, rtol=1e-5, atol=1e-7)
