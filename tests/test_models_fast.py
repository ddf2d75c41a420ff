"""The fast inference runtime against the linen reference on the tiny config: same outputs."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from models_reference import random_params

from depthcache_jax import models
from depthcache_jax.models import api, fast

FAST = models.get_config("tiny")
REFERENCE = FAST.replace(runtime="reference")
BATCH, TEXT_LEN = 2, 16
N = FAST.tokens_per_camera


@pytest.fixture(scope="module")
def params():
    return random_params(FAST, seed=3)


@pytest.fixture(scope="module")
def runtime(params):
    return models.prepare_params(FAST, params)


@pytest.fixture(scope="module")
def batch(params):
    """Fixed layout (3 cameras, example 1's right wrist masked), cameras not at 32² (resized)."""
    rng = np.random.default_rng(0)
    images = {n: rng.integers(0, 256, (BATCH, 24, 40, 3), dtype=np.uint8) for n in FAST.cameras}
    tokens = models.encode_images(REFERENCE, params, images)
    image_tokens, image_mask = models.concat_cameras(
        tokens, jnp.asarray([[True, True, True], [True, True, False]])
    )
    text_tokens = np.zeros((BATCH, TEXT_LEN), np.int32)
    text_mask = np.zeros((BATCH, TEXT_LEN), bool)
    for b, count in enumerate((9, 13)):
        text_tokens[b, :count] = rng.integers(1, FAST.vocab_size, count)
        text_mask[b, :count] = True
    noise = rng.normal(size=(BATCH, FAST.action_horizon, FAST.action_dim)).astype(np.float32)
    return dict(
        images=images,
        image_tokens=image_tokens,
        image_mask=image_mask,
        text_tokens=jnp.asarray(text_tokens),
        text_mask=jnp.asarray(text_mask),
        noise=jnp.asarray(noise),
        sizes=jnp.asarray(rng.integers(1, 5, image_mask.shape), jnp.int32),
        positions=jnp.broadcast_to(jnp.arange(3 * N, dtype=jnp.int32) * 2, image_mask.shape),
    )


def _sample(config, params, b, **kwargs):
    return models.sample_actions(
        config, params, b["image_tokens"], b["image_mask"], kwargs.pop("positions", None),
        b["text_tokens"], b["text_mask"], jax.random.key(0), noise=b["noise"], **kwargs,
    )  # fmt: skip


def _assert_close(fast_out, reference_out, atol_actions, atol_attention):
    np.testing.assert_allclose(fast_out[0], reference_out[0], rtol=0, atol=atol_actions)
    np.testing.assert_allclose(fast_out[1], reference_out[1], rtol=0, atol=atol_attention)
    for extra_fast, extra_reference in zip(fast_out[2:], reference_out[2:]):
        np.testing.assert_array_equal(extra_fast, extra_reference)


def test_encode_images_matches_reference(params, runtime, batch):
    reference = models.encode_images(REFERENCE, params, batch["images"])
    for given in (params, runtime):
        for ours, theirs in zip(models.encode_images(FAST, given, batch["images"]), reference):
            assert ours.shape == theirs.shape and ours.dtype == theirs.dtype
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-5)


OPTIONS = {
    "plain": {},
    "sizes": {"image_sizes": "sizes"},
    "positions": {"positions": "positions"},
    "fastv": {"prune": models.FastVPrune(layer=1, keep=20)},
    "layer1": {"attention_layers": (1,)},
}


@pytest.mark.parametrize("option", sorted(OPTIONS))
def test_sample_actions_matches_reference_fp32(params, runtime, batch, option):
    kwargs = {k: batch[v] if isinstance(v, str) else v for k, v in OPTIONS[option].items()}
    reference = _sample(REFERENCE, params, batch, **dict(kwargs))
    ours = _sample(FAST, runtime, batch, **dict(kwargs))
    _assert_close(ours, reference, 2e-5, 1e-6)


@pytest.mark.parametrize("loop", ["unrolled", "scan"])
def test_euler_loop_forms_agree(params, runtime, batch, loop):
    reference = _sample(REFERENCE, params, batch)
    _assert_close(_sample(FAST.replace(euler_loop=loop), runtime, batch), reference, 2e-5, 1e-6)


def test_raw_tree_and_prepared_params_give_the_same_outputs(params, runtime, batch):
    from_tree = _sample(FAST, params, batch)
    from_runtime = _sample(FAST, runtime, batch)
    np.testing.assert_array_equal(from_tree[0], from_runtime[0])
    np.testing.assert_array_equal(from_tree[1], from_runtime[1])


def test_prepare_params_is_a_relayout(params, runtime):
    """Fused QKV / gate-up per layer, stacks split: the same numbers, nothing computed."""
    assert isinstance(runtime, models.RuntimeParams)
    assert len(runtime.prefix_layers) == len(runtime.action_layers) == FAST.depth
    layers = params["PaliGemma"]["llm"]["layers"]
    layer = runtime.action_layers[1]
    expert = FAST.action_expert
    q = layer["qkv"][:, : expert.num_heads * expert.head_dim].reshape(expert.width, -1, 16)
    np.testing.assert_array_equal(q.transpose(1, 0, 2), layers["attn"]["q_einsum_1"]["w"][1])
    gating = layers["mlp_1"]["gating_einsum"][1]
    np.testing.assert_array_equal(layer["gate_up"], np.concatenate([gating[0], gating[1]], 1))
    unused = params["PaliGemma"]["llm"]["final_norm"]["scale"].size  # sampling never reads it
    assert sum(x.size for x in jax.tree.leaves(runtime)) == models.count_params(params) - unused


def test_bfloat16_matches_reference_within_bf16_tolerance(params, batch):
    bf16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    fast_bf16, reference_bf16 = FAST.replace(dtype="bfloat16"), REFERENCE.replace(dtype="bfloat16")
    reference = _sample(reference_bf16, bf16, batch)
    ours = _sample(fast_bf16, models.prepare_params(fast_bf16, bf16), batch)
    assert ours[0].dtype == jnp.float32 and ours[1].dtype == jnp.float32
    scale = float(np.abs(reference[0]).max())
    assert float(np.abs(ours[0] - reference[0]).max()) <= 0.02 * scale
    np.testing.assert_allclose(ours[1], reference[1], rtol=0, atol=2e-3)


def test_cudnn_attention_branch_matches_reference(params, runtime, batch, monkeypatch):
    """The flash-attention branch (the statistic from the text rows alone, the mask as a bias,
    padding rows kept finite) checked on the CPU by routing it to the XLA implementation."""
    plain = jax.nn.dot_product_attention
    monkeypatch.setattr(fast, "_use_cudnn", lambda *args, **kwargs: True)
    monkeypatch.setattr(
        jax.nn,
        "dot_product_attention",
        lambda *a, implementation=None, **k: plain(*a, implementation="xla", **k),
    )
    config = FAST.replace(name="tiny-cudnn-branch")  # a fresh static config: a fresh trace
    for kwargs in ({}, {"image_sizes": batch["sizes"]}, {"prune": models.FastVPrune(1, 20)}):
        reference = _sample(REFERENCE, params, batch, **kwargs)
        _assert_close(_sample(config, runtime, batch, **kwargs), reference, 2e-5, 1e-6)
    tokens = models.encode_images(config, runtime, batch["images"])
    for ours, theirs in zip(tokens, models.encode_images(REFERENCE, params, batch["images"])):
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-5)
    # training differentiates through the branch (the mask as a bias, padded query rows)
    kwargs = {"image_sizes": batch["sizes"]}
    ours, grads = jax.value_and_grad(functools.partial(_loss, config))(params, batch, kwargs)
    theirs, ref_grads = jax.value_and_grad(functools.partial(_loss, REFERENCE))(
        params, batch, kwargs
    )
    np.testing.assert_allclose(ours, theirs, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * (float(jnp.abs(b).max()) + 1e-12))


@pytest.mark.skipif(jax.default_backend() == "gpu", reason="cuDNN may be available")
def test_auto_attention_is_xla_off_gpu():
    spec = jax.ShapeDtypeStruct((1, 8, 2, 16), jnp.bfloat16)
    assert not fast.cudnn_attention_supported(spec, spec, with_bias=True)


def test_fast_sample_compiles_once_per_shape(runtime, batch):
    config = FAST.replace(name="tiny-fast-trace-count")
    before = api.TRACES["sample_actions"]
    sample = functools.partial(_sample, config, runtime)
    sample(batch)
    sample(dict(batch, image_tokens=batch["image_tokens"] * 2, noise=batch["noise"] + 1))
    assert api.TRACES["sample_actions"] - before == 1
    shorter = dict(
        batch, image_tokens=batch["image_tokens"][:, :40], image_mask=batch["image_mask"][:, :40]
    )
    sample(shorter)
    sample(dict(shorter, image_tokens=shorter["image_tokens"] + 1))
    assert api.TRACES["sample_actions"] - before == 2


def test_reference_runtime_rejects_runtime_params(runtime, batch):
    with pytest.raises(TypeError, match="reference runtime"):
        _sample(REFERENCE, runtime, batch)


def test_config_rejects_unknown_runtime_options():
    for field, value in (("runtime", "turbo"), ("attention_impl", "flash"), ("euler_loop", "x")):
        with pytest.raises(ValueError, match=field):
            FAST.replace(**{field: value})


def test_random_params_have_the_tree_and_dtype():
    drawn = models.random_params(FAST, jax.random.key(1), "bfloat16")
    abstract = jax.eval_shape(functools.partial(models.init_params, FAST), jax.random.key(0))
    assert jax.tree.structure(drawn) == jax.tree.structure(abstract)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(drawn))
    ada = drawn["PaliGemma"]["llm"]["layers"]["pre_attention_norm_1"]["Dense_0"]["kernel"]
    assert float(jnp.abs(ada).max()) > 0  # unlike init_params, the adaptive norms are live


def _loss(config, params, b, kwargs):
    actions = jnp.asarray(np.random.default_rng(4).normal(size=b["noise"].shape), jnp.float32)
    return models.compute_loss(
        config, params, b["image_tokens"], b["image_mask"], kwargs.get("positions"),
        b["text_tokens"], b["text_mask"], actions, jax.random.key(5), noise=b["noise"],
        time=jnp.array([0.3, 0.8]), image_sizes=kwargs.get("image_sizes"),
    ).mean()  # fmt: skip


def test_training_loss_and_gradients_match_the_joint_pass(params, batch):
    """The fast training path (prefix pass, then one suffix pass at each example's own time)
    gives openpi's joint block-causal pass's loss and gradients, with the masked camera, padded
    text, proportional attention and position ids."""
    cases = ({}, {"image_sizes": batch["sizes"]}, {"positions": batch["positions"]})
    for kwargs in cases:
        ref_loss, ref_grads = jax.value_and_grad(functools.partial(_loss, REFERENCE))(
            params, batch, kwargs
        )
        loss, grads = jax.value_and_grad(functools.partial(_loss, FAST))(params, batch, kwargs)
        np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)
        flat_ref = jax.tree.leaves_with_path(ref_grads)
        for (path, ours), (_, theirs) in zip(jax.tree.leaves_with_path(grads), flat_ref):
            scale = float(jnp.abs(theirs).max()) + 1e-12
            err = float(jnp.abs(ours - theirs).max())
            assert err <= 1e-4 * scale, (jax.tree_util.keystr(path), err, scale)
        assert float(jnp.abs(ref_grads["action_out_proj"]["kernel"]).sum()) > 0


def test_training_velocity_two_times_differ_per_example(params, batch):
    """Each example's velocity follows its own time: swapping the times of two identical
    examples swaps their velocities (the modulations are per example, not shared)."""
    b = jax.tree.map(lambda x: jnp.stack([x[0], x[0]]) if x.ndim else x, dict(batch, images=None))
    args = (b["image_tokens"], b["image_mask"], None, b["text_tokens"], b["text_mask"], b["noise"])
    v = api.joint_velocity(FAST, params, *args, jnp.array([0.2, 0.9]))
    swapped = api.joint_velocity(FAST, params, *args, jnp.array([0.9, 0.2]))
    np.testing.assert_allclose(v[0], swapped[1], rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(v[0] - v[1]).max()) > 1e-3
    reference = api.joint_velocity(REFERENCE, params, *args, jnp.array([0.2, 0.9]))
    np.testing.assert_allclose(v, reference, rtol=1e-4, atol=1e-5)


def test_joint_velocity_rejects_a_time_per_batch_mismatch(params, batch):
    args = (batch["image_tokens"], batch["image_mask"], None, batch["text_tokens"])
    with pytest.raises(ValueError, match=r"time: expected shape \(2,\)"):
        api.joint_velocity(FAST, params, *args, batch["text_mask"], batch["noise"], jnp.ones(3))


def test_compute_loss_names_a_wrong_action_or_noise_shape(params, batch):
    args = (batch["image_tokens"], batch["image_mask"], None, batch["text_tokens"])
    unpadded = jnp.zeros((BATCH, FAST.action_horizon, 7))  # the sim's 7 dims, not padded
    with pytest.raises(ValueError, match=rf"actions: expected shape \(B, H, {FAST.action_dim}\)"):
        models.compute_loss(FAST, params, *args, batch["text_mask"], unpadded, jax.random.key(0))
    with pytest.raises(ValueError, match="noise: expected shape"):
        models.compute_loss(
            FAST, params, *args, batch["text_mask"], batch["noise"], jax.random.key(0),
            noise=batch["noise"][:, :3],
        )  # fmt: skip


def test_training_asks_cudnn_for_a_backward_and_sampling_does_not(params, batch, monkeypatch):
    """The prefix attention under `compute_loss` probes cuDNN with its gradient (a batched bias's
    backward can be refused where the forward compiles); sampling probes the forward only."""
    asked = []
    monkeypatch.setattr(
        fast, "cudnn_attention_supported", lambda q, k, bias, grad=False: asked.append(grad)
    )
    config = FAST.replace(name="tiny-probe-wiring", dtype="bfloat16")  # cuDNN is asked in bf16
    bf16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    _loss(config, bf16, batch, {})
    assert asked and all(asked)
    asked.clear()
    _sample(config, bf16, batch)
    assert asked and not any(asked)
