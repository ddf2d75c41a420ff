"""pi0.5 model on the tiny config: masks, positions, attention, lean layout, FastV, compile counts."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from models_reference import prefix_attention, random_params

from depthcache_jax import models
from depthcache_jax.models import api, common, pi05

CONFIG = models.get_config("tiny")
BATCH, TEXT_LEN = 2, 16
N = CONFIG.tokens_per_camera  # 16 tokens per camera


@pytest.fixture(scope="module")
def params():
    return random_params(CONFIG)


def _text(valid=(9, 13)):
    tokens = np.zeros((BATCH, TEXT_LEN), np.int32)
    mask = np.zeros((BATCH, TEXT_LEN), bool)
    rng = np.random.default_rng(1)
    for b, count in enumerate(valid):
        tokens[b, :count] = rng.integers(1, CONFIG.vocab_size, count)
        mask[b, :count] = True
    return tokens, mask


@pytest.fixture(scope="module")
def batch(params):
    """openpi's fixed layout: 3 cameras × 16 tokens; example 1's right wrist is masked."""
    rng = np.random.default_rng(0)
    images = {
        name: rng.integers(0, 256, (BATCH, 24, 32, 3), dtype=np.uint8) for name in CONFIG.cameras
    }
    tokens = models.encode_images(CONFIG, params, images)
    camera_mask = np.array([[True, True, True], [True, True, False]])
    image_tokens, image_mask = models.concat_cameras(tokens, jnp.asarray(camera_mask))
    text_tokens, text_mask = _text()
    noise = rng.normal(size=(BATCH, CONFIG.action_horizon, CONFIG.action_dim)).astype(np.float32)
    return dict(
        image_tokens=image_tokens,
        image_mask=image_mask,
        text_tokens=jnp.asarray(text_tokens),
        text_mask=jnp.asarray(text_mask),
        noise=jnp.asarray(noise),
    )


def _sample(params, b, config=CONFIG, positions=None, **kwargs):
    return models.sample_actions(
        config, params, b["image_tokens"], b["image_mask"], positions, b["text_tokens"],
        b["text_mask"], jax.random.key(0), noise=b["noise"], **kwargs,
    )  # fmt: skip


def test_encode_images_shapes_and_input_kinds(params):
    rng = np.random.default_rng(0)
    uint8 = rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    as_float = uint8.astype(np.float32) / 255.0 * 2.0 - 1.0
    from_uint8 = models.encode_images(CONFIG, params, {"base_0_rgb": uint8})
    from_float = models.encode_images(CONFIG, params, {"base_0_rgb": as_float})
    assert len(from_uint8) == 1 and from_uint8[0].shape == (2, N, CONFIG.width)
    np.testing.assert_allclose(from_uint8[0], from_float[0], atol=1e-5)
    with pytest.raises(ValueError, match="unknown cameras"):
        models.encode_images(CONFIG, params, {"top_rgb": uint8})


def test_resize_with_pad_keeps_aspect_and_pads_black():
    image = jnp.ones((1, 16, 32, 3))
    out = common.resize_with_pad(image, 32, 32)
    assert out.shape == (1, 32, 32, 3)
    np.testing.assert_array_equal(out[0, :8], -1.0)
    np.testing.assert_array_equal(out[0, 24:], -1.0)
    np.testing.assert_allclose(out[0, 8:24], 1.0)


def test_prefix_positions_rules():
    image_mask = jnp.array([[True, True, False, True]])
    text_mask = jnp.array([[True, True, False]])
    positions, offset = models.prefix_positions(image_mask, text_mask)
    np.testing.assert_array_equal(positions, [[0, 1, 1, 2, 3, 4, 4]])  # openpi cumsum(mask) - 1
    assert int(offset[0]) == 5  # number of valid prefix tokens
    # explicit original patch ids: text continues after the largest valid id, suffix after it
    explicit = jnp.array([[0, 5, 11, 7]])
    positions, offset = models.prefix_positions(image_mask, text_mask, explicit)
    np.testing.assert_array_equal(positions, [[0, 5, 11, 7, 8, 9, 9]])
    assert int(offset[0]) == 10
    # cumsum(mask) - 1 given explicitly is the same as the default rule
    cumsum = jnp.cumsum(image_mask, axis=1) - 1
    np.testing.assert_array_equal(
        models.prefix_positions(image_mask, text_mask, cumsum)[0][:, [0, 1, 3, 4, 5]],
        models.prefix_positions(image_mask, text_mask)[0][:, [0, 1, 3, 4, 5]],
    )
    no_image = models.prefix_positions(jnp.zeros((1, 2), bool), text_mask, jnp.array([[3, 4]]))
    np.testing.assert_array_equal(no_image[0][0, 2:4], [0, 1])


def test_outputs_shapes_and_finite(params, batch):
    actions, attention = _sample(params, batch)
    assert actions.shape == (BATCH, CONFIG.action_horizon, CONFIG.action_dim)
    assert attention.shape == (BATCH, 3 * N) and attention.dtype == jnp.float32
    assert np.isfinite(actions).all() and np.isfinite(attention).all()
    np.testing.assert_array_equal(attention[1, 2 * N :], 0.0)  # masked camera gets none
    assert (attention.sum(axis=1) < 1.0).all()  # text also attends to text


def test_masked_tokens_do_not_change_outputs(params, batch):
    actions, attention = _sample(params, batch)
    rng = np.random.default_rng(5)
    garbage = dict(batch)
    noise = jnp.asarray(rng.normal(0, 100, batch["image_tokens"].shape), jnp.float32)
    garbage["image_tokens"] = jnp.where(
        batch["image_mask"][..., None], batch["image_tokens"], noise
    )
    random_ids = jnp.asarray(rng.integers(1, CONFIG.vocab_size, batch["text_tokens"].shape))
    garbage["text_tokens"] = jnp.where(batch["text_mask"], batch["text_tokens"], random_ids)
    actions2, attention2 = _sample(params, garbage)
    np.testing.assert_allclose(actions2, actions, atol=1e-6)
    np.testing.assert_allclose(attention2, attention, atol=1e-7)


def test_attention_equals_explicit_reference(params, batch):
    positions = np.asarray(
        models.prefix_positions(batch["image_mask"], batch["text_mask"])[0]
    )  # fmt: skip
    reference = prefix_attention(
        CONFIG, params, batch["image_tokens"], np.asarray(batch["image_mask"]),
        batch["text_tokens"], np.asarray(batch["text_mask"]), positions,
    )  # fmt: skip
    _, attention = _sample(params, batch)
    np.testing.assert_allclose(attention, reference.mean(axis=0), rtol=1e-4, atol=1e-6)
    _, layer1 = _sample(params, batch, attention_layers=(1,))
    np.testing.assert_allclose(layer1, reference[1], rtol=1e-4, atol=1e-6)


def test_lean_layout_equals_fixed_layout(params, batch):
    """Dropping example-1-style masked cameras and text padding is output-preserving."""
    fixed = dict(batch)
    fixed["image_mask"] = batch["image_mask"].at[:, 2 * N :].set(False)  # right wrist off for all
    fixed["image_tokens"] = batch["image_tokens"].at[:, 2 * N :].set(0.0)
    actions_fixed, attention_fixed = _sample(params, fixed)
    lean = dict(fixed)
    lean["image_tokens"] = fixed["image_tokens"][:, : 2 * N]
    lean["image_mask"] = fixed["image_mask"][:, : 2 * N]
    # both examples' text trimmed to the longest valid prompt (13); example 0 keeps 4 pads
    lean["text_tokens"] = fixed["text_tokens"][:, :13]
    lean["text_mask"] = fixed["text_mask"][:, :13]
    actions_lean, attention_lean = _sample(params, lean)
    np.testing.assert_allclose(actions_lean, actions_fixed, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(attention_lean, attention_fixed[:, : 2 * N], rtol=1e-5, atol=1e-7)


def test_explicit_positions_shift_is_invariant(params, batch):
    """Explicit ids: text and suffix offsets follow, so a global shift changes nothing (RoPE)."""
    cumsum = jnp.cumsum(batch["image_mask"], axis=1) - 1
    actions, attention = _sample(params, batch)
    actions_same, _ = _sample(params, batch, positions=cumsum)
    np.testing.assert_allclose(actions_same, actions, atol=1e-6)
    actions_shift, attention_shift = _sample(params, batch, positions=cumsum + 7)
    np.testing.assert_allclose(actions_shift, actions, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(attention_shift, attention, rtol=1e-4, atol=1e-6)
    # original patch ids with a gap after a dropped token: a valid, different layout
    gapped = jnp.broadcast_to(jnp.arange(3 * N) * 2, cumsum.shape)
    actions_gap, _ = _sample(params, batch, positions=gapped)
    assert np.isfinite(actions_gap).all()
    assert np.abs(actions_gap - actions).max() > 1e-6


def test_proportional_attention(params, batch):
    actions, attention = _sample(params, batch)
    ones = jnp.ones(batch["image_mask"].shape, jnp.int32)
    actions_ones, attention_ones = _sample(params, batch, image_sizes=ones)
    np.testing.assert_allclose(actions_ones, actions, atol=1e-6)
    np.testing.assert_allclose(attention_ones, attention, atol=1e-7)
    sizes = jnp.asarray(np.random.default_rng(2).integers(1, 5, ones.shape), jnp.int32)
    positions = np.asarray(models.prefix_positions(batch["image_mask"], batch["text_mask"])[0])
    reference = prefix_attention(
        CONFIG, params, batch["image_tokens"], np.asarray(batch["image_mask"]),
        batch["text_tokens"], np.asarray(batch["text_mask"]), positions, np.asarray(sizes),
    )  # fmt: skip
    actions_sized, attention_sized = _sample(params, batch, image_sizes=sizes)
    np.testing.assert_allclose(attention_sized, reference.mean(axis=0), rtol=1e-4, atol=1e-6)
    assert np.abs(actions_sized - actions).max() > 1e-6


def test_fastv_keeps_top_k_and_full_keep_is_identity(params, batch):
    keep = 20
    actions, attention = _sample(params, batch)
    positions = np.asarray(models.prefix_positions(batch["image_mask"], batch["text_mask"])[0])
    reference = prefix_attention(
        CONFIG, params, batch["image_tokens"], np.asarray(batch["image_mask"]),
        batch["text_tokens"], np.asarray(batch["text_mask"]), positions,
    )  # fmt: skip
    pruned_actions, after_cut, kept = _sample(
        params, batch, prune=models.FastVPrune(layer=1, keep=keep), attention_layers=(1,)
    )
    for b in range(BATCH):
        scores = np.where(np.asarray(batch["image_mask"][b]), reference[0, b], -np.inf)
        expected = np.zeros(3 * N, bool)
        expected[np.argsort(-scores, kind="stable")[:keep]] = True
        np.testing.assert_array_equal(kept[b], expected)
    np.testing.assert_array_equal(after_cut[~np.asarray(kept)], 0.0)  # pruned: no attention
    assert (after_cut[np.asarray(kept)] > 0).all()
    assert np.isfinite(pruned_actions).all()
    full_actions, full_attention, full_kept = _sample(
        params, batch, prune=models.FastVPrune(layer=1, keep=3 * N)
    )
    np.testing.assert_array_equal(full_kept, batch["image_mask"])
    np.testing.assert_allclose(full_actions, actions, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(full_attention, attention, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="prune"):
        _sample(params, batch, prune=models.FastVPrune(layer=CONFIG.depth, keep=4))


DEEP = CONFIG.replace(
    name="tiny-depth3",
    prefix_expert=dataclasses.replace(CONFIG.prefix_expert, depth=3),
    action_expert=dataclasses.replace(CONFIG.action_expert, depth=3),
)


@pytest.fixture(scope="module")
def deep(batch):
    """Three layers (so FastV's last full layer, 1, and first pruned layer, 2, differ) and a
    DepthCache-like input: 32 of 48 image tokens valid, scattered, with their patch ids (gaps)."""
    rng = np.random.default_rng(8)
    mask = np.zeros((BATCH, 3 * N), bool)
    for b in range(BATCH):
        mask[b, rng.choice(3 * N, 32, replace=False)] = True
    ids = jnp.broadcast_to(jnp.arange(3 * N, dtype=jnp.int32), mask.shape)
    return random_params(DEEP, seed=3), dict(batch, image_mask=jnp.asarray(mask)), ids


def test_fastv_after_layer_2_equals_reference(deep):
    """The pruned pass against the NumPy reference: ranked by layer 1, kept tokens keep their
    original position ids in layer 2."""
    params, b, ids = deep
    _, after_cut, kept = _sample(
        params, b, config=DEEP, positions=ids, prune=models.FastVPrune(layer=2, keep=20),
        attention_layers=(2,),
    )  # fmt: skip
    image_mask, text_mask = np.asarray(b["image_mask"]), np.asarray(b["text_mask"])
    positions = np.asarray(models.prefix_positions(b["image_mask"], b["text_mask"], ids)[0])
    reference, want_kept = prefix_attention(
        DEEP, params, b["image_tokens"], image_mask, b["text_tokens"], text_mask, positions,
        prune=(2, 20),
    )  # fmt: skip
    np.testing.assert_array_equal(kept, want_kept)
    np.testing.assert_allclose(after_cut, reference[2], rtol=1e-4, atol=1e-6)
    # The ranking layer matters here: layer 0's top 20 is another set.
    by_layer0 = np.argsort(-np.where(image_mask, reference[0], -np.inf), axis=1)[:, :20]
    assert any(set(by_layer0[i]) != set(np.flatnonzero(want_kept[i])) for i in range(BATCH))


def test_fastv_keeping_every_valid_token_equals_the_unpruned_pass(deep):
    """Keeping exactly the 32 valid tokens after layer 2 drops only masked ones: actions and
    attention equal the unpruned pass on the same gapped position ids."""
    params, b, ids = deep
    actions, attention = _sample(params, b, config=DEEP, positions=ids)
    pruned, pruned_attention, kept = _sample(
        params, b, config=DEEP, positions=ids, prune=models.FastVPrune(layer=2, keep=32)
    )
    np.testing.assert_array_equal(kept, b["image_mask"])
    np.testing.assert_allclose(pruned, actions, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pruned_attention, attention, rtol=1e-5, atol=1e-7)
    assert float(np.abs(actions).max()) > 0


def test_cached_sampling_matches_joint_pass(params, batch):
    """One Euler step over the KV cache equals openpi's joint prefix+suffix (training) pass, with
    and without proportional attention (the log-size bias reaches the suffix queries too)."""
    one_step = CONFIG.replace(num_steps=1)
    sizes = jnp.asarray(np.random.default_rng(7).integers(1, 5, batch["image_mask"].shape))
    for image_sizes in (None, sizes):
        actions, _ = _sample(params, batch, config=one_step, image_sizes=image_sizes)
        velocity = api.joint_velocity(
            CONFIG, params, batch["image_tokens"], batch["image_mask"], None,
            batch["text_tokens"], batch["text_mask"], batch["noise"], jnp.ones((BATCH,)),
            image_sizes=image_sizes,
        )  # fmt: skip
        np.testing.assert_allclose(batch["noise"] - actions, velocity, rtol=1e-4, atol=1e-5)


def test_compute_loss_and_grad_finite(params, batch):
    actions = jnp.asarray(np.random.default_rng(4).normal(size=batch["noise"].shape), jnp.float32)

    def loss(p):
        return models.compute_loss(
            CONFIG, p, batch["image_tokens"], batch["image_mask"], None, batch["text_tokens"],
            batch["text_mask"], actions, jax.random.key(5), noise=batch["noise"],
            time=jnp.array([0.3, 0.8]),
        ).mean()  # fmt: skip

    value, grads = jax.jit(jax.value_and_grad(loss))(params)
    assert np.isfinite(value)
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["action_out_proj"]["kernel"]).sum()) > 0


def test_sample_actions_compiles_once_per_token_length(params, batch):
    config = CONFIG.replace(name="tiny-trace-count")  # a fresh static config: a fresh cache
    before = api.TRACES["sample_actions"]
    sample = functools.partial(_sample, params, config=config)
    sample(batch)
    changed = dict(batch, image_tokens=batch["image_tokens"] + 1.0, noise=batch["noise"] * 2)
    sample(changed)
    assert api.TRACES["sample_actions"] - before == 1
    shorter = dict(
        batch, image_tokens=batch["image_tokens"][:, :40], image_mask=batch["image_mask"][:, :40]
    )
    sample(shorter)
    sample(dict(shorter, image_tokens=shorter["image_tokens"] * 0.5))
    assert api.TRACES["sample_actions"] - before == 2


def test_input_errors_name_the_argument(params, batch):
    with pytest.raises(ValueError, match="image_mask"):
        _sample(params, dict(batch, image_mask=batch["image_mask"][:, :5]))
    with pytest.raises(ValueError, match="state"):
        _sample(params, batch, state=jnp.zeros((BATCH, 8)))
    with pytest.raises(ValueError, match="attention_layers"):
        _sample(params, batch, attention_layers=(5,))


def test_bfloat16_compute_matches_float32(params, batch):
    """The pi05 dtype policy (bf16 compute, fp32 softmax/norms) on the tiny config."""
    actions, attention = _sample(params, batch)
    bf16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    actions_bf16, attention_bf16 = _sample(bf16, batch, config=CONFIG.replace(dtype="bfloat16"))
    assert actions_bf16.dtype == attention_bf16.dtype == jnp.float32
    np.testing.assert_allclose(actions_bf16, actions, atol=0.1)
    np.testing.assert_allclose(attention_bf16, attention, atol=2e-3)


def _positions_reference(image_mask, text_mask, image_positions):
    """The position rules as a plain loop over one example."""
    if image_positions is None:
        valid = list(image_mask) + list(text_mask)
        positions, count = [], 0
        for v in valid:
            count += int(v)
            positions.append(count - 1)
        return positions, count
    valid_ids = [int(p) for p, m in zip(image_positions, image_mask) if m]
    last = max(valid_ids, default=-1)
    positions = [int(p) for p in image_positions]
    for v in text_mask:
        last += int(v)
        positions.append(last)
    valid = list(image_mask) + list(text_mask)
    offset = max((p for p, v in zip(positions, valid) if v), default=-1) + 1
    return positions, offset


@given(
    image_mask=arrays(np.bool_, (2, 6)),
    text_mask=arrays(np.bool_, (2, 4)),
    ids=arrays(np.int32, (2, 6), elements=st.integers(0, 40)),
    explicit=st.booleans(),
)
def test_prefix_positions_match_loop_reference(image_mask, text_mask, ids, explicit):
    image_positions = ids if explicit else None
    positions, offset = models.prefix_positions(
        jnp.asarray(image_mask), jnp.asarray(text_mask), None if not explicit else jnp.asarray(ids)
    )
    for b in range(2):
        expected, expected_offset = _positions_reference(
            image_mask[b], text_mask[b], None if image_positions is None else ids[b]
        )
        valid = np.concatenate([image_mask[b], text_mask[b]])
        np.testing.assert_array_equal(np.asarray(positions[b])[valid], np.asarray(expected)[valid])
        assert int(offset[b]) == expected_offset


# ---- openpi's numerics (issue 12, item 5) ---------------------------------------------------------


def _resize_reference(images, height, width):
    """openpi's model-side resize_with_pad: jax.image.resize with its default antialiasing."""
    batch, in_h, in_w, channels = images.shape
    ratio = max(in_w / width, in_h / height)
    new_h, new_w = int(in_h / ratio), int(in_w / ratio)
    resized = jnp.clip(jax.image.resize(images, (batch, new_h, new_w, channels), "linear"), -1, 1)
    top, left = (height - new_h) // 2, (width - new_w) // 2
    pads = ((0, 0), (top, height - new_h - top), (left, width - new_w - left), (0, 0))
    return jnp.pad(resized, pads, constant_values=-1.0)


@pytest.mark.parametrize("shape", [(180, 320), (100, 50)], ids=["shrink", "enlarge"])
def test_resize_with_pad_antialiases_like_openpi(shape):
    noisy = np.random.default_rng(0).uniform(-1, 1, (2, *shape, 3)).astype(np.float32)
    out = common.resize_with_pad(jnp.asarray(noisy), 224, 224)
    assert out.shape == (2, 224, 224, 3)
    np.testing.assert_allclose(out, _resize_reference(jnp.asarray(noisy), 224, 224), atol=1e-6)
    if shape == (180, 320):  # a noisy shrink is where sampling and averaging differ
        new_h = int(180 / (320 / 224))
        aliased = jax.image.resize(noisy, (2, new_h, 224, 3), "linear", antialias=False)
        top = (224 - new_h) // 2
        assert np.abs(np.asarray(out[:, top : top + new_h]) - np.asarray(aliased)).max() > 0.1


def test_euler_times_accumulate_dt_in_float32_like_openpi():
    times, time = [], np.float32(1.0)
    for _ in range(10):
        times.append(time)
        time = np.float32(time + np.float32(-0.1))
    np.testing.assert_array_equal(common.euler_times(10), np.asarray(times, np.float32))
    assert common.euler_times(10)[3] != np.float32(0.7)  # the drift openpi's loop has


def test_bf16_heads_run_in_float32_and_modulation_in_bf16(params):
    """openpi's placement in bf16: f32 inputs promote the bf16 time-MLP / action_in_proj weights;
    the adaRMS modulation Dense runs in bf16 on the bf16-rounded condition."""
    bf16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    config = CONFIG.replace(dtype="bfloat16")
    time = jnp.array([0.7, 0.3], jnp.float32)
    cond = pi05._time_condition(config, bf16, time)
    assert cond.dtype == jnp.float32
    up = lambda p: jax.tree.map(lambda x: x.astype(jnp.float32), p)
    expected = pi05._time_condition(
        CONFIG, {k: up(bf16[k]) for k in ("time_mlp_in", "time_mlp_out")}, time
    )
    np.testing.assert_array_equal(cond, expected)
    assert (
        pi05._dense(bf16["action_in_proj"], jnp.ones((1, 2, 32), jnp.float32)).dtype == jnp.float32
    )
    assert (
        pi05._dense(bf16["action_out_proj"], jnp.ones((1, 2, 32), jnp.bfloat16)).dtype
        == jnp.bfloat16
    )

    from depthcache_jax.models.gemma import AdaRMSNorm

    dense = jax.tree.map(lambda p: p[0], bf16["PaliGemma"]["llm"]["layers"]["pre_attention_norm_1"])
    x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 4, 32)), jnp.bfloat16)
    _, gate = AdaRMSNorm().apply({"params": dense}, x, cond)
    kernel, bias = dense["Dense_0"]["kernel"], dense["Dense_0"]["bias"]
    modulation = cond.astype(jnp.bfloat16) @ kernel + bias
    assert gate.dtype == jnp.bfloat16
    np.testing.assert_array_equal(gate[:, 0], jnp.split(modulation, 3, axis=-1)[2])


def test_euler_update_rounds_dt_v_to_the_velocity_dtype():
    """openpi's ``x_t + dt · v_t``: the product in v_t's dtype (bf16), the sum in f32."""
    rng = np.random.default_rng(4)
    x_t = jnp.asarray(rng.normal(size=(2, 10, 32)), jnp.float32)
    v_t = jnp.asarray(rng.normal(size=(2, 10, 32)), jnp.bfloat16)
    out = pi05.euler_update(x_t, v_t, 3)
    assert out.dtype == jnp.float32
    product = (jnp.bfloat16(-1.0 / 3) * v_t).astype(jnp.float32)
    np.testing.assert_array_equal(out, x_t + product)
    assert (
        np.abs(np.asarray(out - (x_t + np.float32(-1.0 / 3) * v_t.astype(jnp.float32)))).max() > 0
    )
