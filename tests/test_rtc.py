"""Real-Time Chunking (`models.rtc`) against independent references.

- the published guidance-weight schedule (10 steps, β = 5) as numbers, and the paper's τ form;
- the soft mask for a few (d, s, H) written out, and the paper's case formula in NumPy;
- the guided sampler on a linear velocity field ``v(x, t) = A·x + b + t·c`` whose Jacobian is
  ``A``, so every guided step is computed by hand in float64 NumPy;
- jit / vmap / scan, one compile for every delay;
- on the real samplers (reference and fast runtimes, the shipped ``policy_cpu``): d = 0 and s = H
  (W = 0) give plain sampling's actions bit for bit, and guidance pulls the frozen actions onto
  the previous chunk.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from models_reference import random_params

from depthcache_jax import models
from depthcache_jax.models import api, rtc
from depthcache_jax.models.checkpoint import shipped_checkpoint
from depthcache_jax.models.common import euler_times, euler_update

E = np.e


# ---- the guidance weight ------------------------------------------------------------------------

#: w(t) = min(5, ((1 − t)² + t²)/(t(1 − t))) at t = 1, 0.9, …, 0.1, by hand: t = 1 → cap (the
#: ratio diverges); 0.9 → 0.82/0.09 = 9.1 → 5; 0.8 → 0.68/0.16 = 17/4; 0.7 → 0.58/0.21 = 58/21;
#: 0.6 → 0.52/0.24 = 13/6; 0.5 → 0.5/0.25 = 2; then symmetric (w(t) = w(1 − t)).
PUBLISHED_WEIGHTS = [5.0, 5.0, 17 / 4, 58 / 21, 13 / 6, 2.0, 13 / 6, 58 / 21, 17 / 4, 5.0]


def test_guidance_weight_is_the_published_schedule_for_10_steps():
    times = jnp.asarray(euler_times(10))
    weights = jax.vmap(rtc.guidance_weight, in_axes=(0, None))(times, 5.0)
    # the times carry openpi's float32 drift (0.70000005, ...), hence 1e-5
    np.testing.assert_allclose(weights, PUBLISHED_WEIGHTS, rtol=0, atol=1e-5)
    np.testing.assert_allclose(
        weights, [5, 5, 4.25, 2.76, 2.17, 2.0, 2.17, 2.76, 4.25, 5], rtol=0, atol=5e-3
    )


def test_guidance_weight_is_the_cap_where_the_ratio_diverges():
    for time in (1.0, 0.0):
        for beta in (5.0, 0.5, 100.0):
            assert float(rtc.guidance_weight(time, beta)) == beta
    grad = jax.grad(lambda t: rtc.guidance_weight(t, 5.0))(1.0)
    assert np.isfinite(grad)  # no nan leaks through the branch not taken


@given(st.floats(0.01, 0.99), st.floats(0.5, 20.0))
def test_guidance_weight_is_the_papers_tau_form(time, beta):
    # PI's code: c = (1 − τ)/τ, inv_r2 = (τ² + (1 − τ)²)/(1 − τ)², w = min(c·inv_r2, β), τ = 1 − t
    tau = 1.0 - time
    expected = min(((1 - tau) / tau) * (tau**2 + (1 - tau) ** 2) / (1 - tau) ** 2, beta)
    np.testing.assert_allclose(rtc.guidance_weight(time, beta), expected, rtol=2e-5)


# ---- the soft mask ------------------------------------------------------------------------------

#: (d, s, H) → W, written out. Exp schedule W = c·(eᶜ − 1)/(e − 1) with c = (H − s − i)/(H − s − d
#: + 1); the first case's c are PI's docstring example (1 1 4/5 3/5 2/5 1/5 0 0 0 0).
WRITTEN_OUT_MASKS = {
    # c = 4/5, 3/5, 2/5, 1/5 after d = 2 ones; H − s = 6
    (2, 4, 10): [1, 1, 0.570589019, 0.2870723953, 0.1144922072, 0.0257702496, 0, 0, 0, 0],
    # d = 0: c = 5/6 … 1/6 from the start; H − s = 5
    (0, 5, 10): [
        0.6309480539,
        0.3677060908,
        0.1887703344,
        0.0767457388,
        0.017591256,
        0,
        0,
        0,
        0,
        0,
    ],
    # c = 2/3, 1/3 after d = 3 ones; H − s = 5
    (3, 3, 8): [1, 1, 1, 0.3677060908, 0.0767457388, 0, 0, 0],
    # d = 0, s = H: no overlap, no guidance
    (0, 10, 10): [0] * 10,
    # d = s = H − d: only the frozen actions
    (2, 2, 4): [1, 1, 0, 0],
    # d > H − s (outside the paper's d ≤ s ≤ H − d): d is clipped to H − s = 2, as PI's code does
    (4, 8, 10): [1, 1, 0, 0, 0, 0, 0, 0, 0, 0],
}


@pytest.mark.parametrize("case", sorted(WRITTEN_OUT_MASKS))
def test_prefix_weights_written_out(case):
    delay, horizon_s, horizon = case
    weights = rtc.prefix_weights(delay, horizon_s, horizon)
    np.testing.assert_allclose(weights, WRITTEN_OUT_MASKS[case], rtol=1e-6, atol=1e-7)
    hard = rtc.prefix_weights(delay, horizon_s, horizon, "zeros")
    expected = (np.arange(horizon) < min(delay, horizon - horizon_s)).astype(np.float32)
    np.testing.assert_array_equal(hard, expected)


def _paper_mask(delay, horizon_s, horizon):
    """The paper's soft mask, case by case."""
    weights = np.zeros(horizon)
    end = horizon - horizon_s
    for i in range(horizon):
        if i < delay:
            weights[i] = 1.0
        elif i < end:
            c = (end - i) / (end - delay + 1)
            weights[i] = c * (np.exp(c) - 1) / (E - 1)
    return weights


@given(st.integers(1, 16), st.data())
def test_prefix_weights_are_the_papers_case_formula(horizon, data):
    delay = data.draw(st.integers(0, horizon // 2))
    horizon_s = data.draw(st.integers(delay, horizon - delay))  # the paper's d ≤ s ≤ H − d
    np.testing.assert_allclose(
        rtc.prefix_weights(delay, horizon_s, horizon),
        _paper_mask(delay, horizon_s, horizon),
        rtol=1e-6,
        atol=1e-7,
    )


def test_prefix_weights_broadcast_over_a_batch_of_delays():
    delays, horizons = jnp.asarray([0, 2, 3]), jnp.asarray([5, 4, 3])
    batched = rtc.prefix_weights(delays, horizons, 10)
    assert batched.shape == (3, 10)
    for row, d, s in zip(batched, delays, horizons):
        np.testing.assert_array_equal(row, rtc.prefix_weights(int(d), int(s), 10))


# ---- a linear velocity field, by hand ----------------------------------------------------------

H, D = 6, 3  # chunk length and action dims of the linear field


def _field(seed):
    """``(A [n, n], b [n], c [n])`` of ``v(x, t) = A·vec(x) + b + t·c``, n = H·D (couples steps)."""
    rng = np.random.default_rng(seed)
    n = H * D
    return (
        0.5 * rng.normal(size=(n, n)) / np.sqrt(n),
        rng.normal(size=n),
        rng.normal(size=n),
    )


def _jax_velocity(field):
    a, b, c = (jnp.asarray(part, jnp.float32) for part in field)

    def velocity(x, time, _):
        flat = x.reshape(*x.shape[:-2], H * D)
        return (flat @ a.T + b + time * c).reshape(x.shape)

    return velocity


def _numpy_step(field, x, time, target, weights, beta, num_steps):
    """One guided step in float64, from the formulas: x̂₀ = x − t·v, e = W⊙(Y − x̂₀),
    g = (I − t·A)ᵀ e, w = min(β, ((1 − t)² + t²)/(t(1 − t))) (β at t = 1), x ← x − (v − w·g)/N."""
    a, b, c = field
    flat = np.asarray(x, np.float64).reshape(H * D)
    v = a @ flat + b + time * c
    x0_hat = flat - time * v
    error = np.asarray(weights, np.float64)[:, None] * (target.reshape(H, D) - x0_hat.reshape(H, D))
    g = (np.eye(H * D) - time * a).T @ error.reshape(H * D)
    w = beta if time in (0.0, 1.0) else min(beta, ((1 - time) ** 2 + time**2) / (time * (1 - time)))
    return (flat - (v - w * g) / num_steps).reshape(H, D)


@jax.jit
def _linear_sample(field, noise, target, delay, horizon_s, beta):
    weights = rtc.prefix_weights(delay, horizon_s, H)
    return rtc.sample(
        _jax_velocity(field), noise, target, weights, num_steps=10, max_guidance_weight=beta
    )


@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 3),
    st.integers(0, 3),
    st.floats(0.5, 10.0),
)
def test_guided_sampling_matches_the_linear_field_by_hand(seed, delay, extra, beta):
    horizon_s = min(delay + extra, H - delay)
    field = _field(seed)
    rng = np.random.default_rng(seed + 1)
    noise, target = rng.normal(size=(2, H, D)).astype(np.float32)
    weights = _paper_mask(delay, horizon_s, H)
    velocity = _jax_velocity(field)
    x, x_ref = jnp.asarray(noise), noise.astype(np.float64)
    for k in range(10):
        time = 1.0 - k / 10  # exact in the reference; the sampler's float32 drift is below 1e-6
        # step by step from the same x: one guided step
        step = rtc.guided_step(
            velocity, x, jnp.float32(euler_times(10)[k]), jnp.asarray(target),
            jnp.asarray(weights, jnp.float32), beta, 10,
        )  # fmt: skip
        np.testing.assert_allclose(
            step, _numpy_step(field, x, time, target, weights, beta, 10), rtol=1e-5, atol=1e-5
        )
        x = step
        x_ref = _numpy_step(field, x_ref, time, target, weights, beta, 10)
    np.testing.assert_allclose(x, x_ref, rtol=1e-4, atol=1e-4)
    sampled = _linear_sample(field, noise, target, delay, horizon_s, beta)
    np.testing.assert_allclose(sampled, x_ref, rtol=1e-4, atol=1e-4)


def _plain_euler(velocity, noise, num_steps, unroll):
    """openpi's plain Euler loop, as a scan over the times (the models' default) or unrolled."""
    step = lambda x, time: euler_update(x, velocity(x, time, None), num_steps)
    if unroll:
        x = noise
        for time in euler_times(num_steps):
            x = step(x, jnp.float32(time))
        return x
    return jax.lax.scan(lambda x, time: (step(x, time), None), noise, euler_times(num_steps))[0]


@pytest.mark.full_optimisation  # XLA's optimiser makes the two programs' bits equal
def test_zero_weights_are_plain_euler_bit_for_bit_on_the_linear_field():
    # The field is a jit argument, as a model's params are: a closed-over constant matrix may be
    # laid out otherwise once the backward pass reads it too, and its products then round apart.
    field = _field(0)
    noise, target = np.random.default_rng(1).normal(size=(2, H, D)).astype(np.float32)
    plains = {}
    for unroll in (False, True):
        plains[unroll] = jax.jit(
            lambda f, n, unroll=unroll: _plain_euler(_jax_velocity(f), n, 10, unroll)
        )(field, noise)
        guided = jax.jit(
            lambda f, n, y, unroll=unroll: rtc.sample(
                _jax_velocity(f), n, y, jnp.zeros(H), num_steps=10, unroll=unroll
            )
        )(field, noise, target)
        np.testing.assert_array_equal(guided, plains[unroll])
    zero = _linear_sample(field, noise, target, 0, H, 5.0)  # d = 0, s = H: W = 0
    np.testing.assert_array_equal(zero, plains[False])


def test_guidance_pulls_the_frozen_actions_onto_the_previous_chunk():
    field = _field(2)
    noise, target = np.random.default_rng(3).normal(size=(2, H, D)).astype(np.float32)
    plain = _linear_sample(field, noise, target, 0, H, 5.0)
    guided = _linear_sample(field, noise, target, 2, 3, 5.0)
    assert np.abs(guided[:2] - target[:2]).mean() < 0.5 * np.abs(plain[:2] - target[:2]).mean()
    np.testing.assert_allclose(guided[3:], plain[3:], atol=2.0)  # the free tail stays a sample


# ---- jit / vmap / scan, one compile ------------------------------------------------------------


def test_one_compile_serves_every_delay_and_horizon():
    field = _field(4)
    velocity = _jax_velocity(field)
    noise, target = np.random.default_rng(5).normal(size=(2, H, D)).astype(np.float32)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(delay, horizon_s, beta):
        weights = rtc.prefix_weights(delay, horizon_s, H)
        return rtc.sample(velocity, noise, target, weights, num_steps=10, max_guidance_weight=beta)

    outs = [run(d, s, b) for d, s, b in ((0, 6, 5.0), (1, 3, 5.0), (2, 2, 2.0), (3, 3, 10.0))]
    assert len({np.asarray(out).tobytes() for out in outs}) == 4


def test_vmap_over_examples_matches_a_loop():
    field = _field(6)
    rng = np.random.default_rng(7)
    noise, target = rng.normal(size=(2, 4, H, D)).astype(np.float32)
    delays, horizons = np.asarray([0, 1, 2, 3]), np.asarray([6, 4, 2, 3])
    betas = np.asarray([5.0, 5.0, 1.0, 8.0], np.float32)
    batched = jax.vmap(_linear_sample, in_axes=(None, 0, 0, 0, 0, 0))(
        field, noise, target, delays, horizons, betas
    )
    for i in range(4):
        single = _linear_sample(field, noise[i], target[i], delays[i], horizons[i], betas[i])
        np.testing.assert_allclose(batched[i], single, rtol=1e-6, atol=1e-6)


def test_batched_weights_match_a_loop_without_vmap():
    """A leading batch axis handled by `sample` itself (the models' way: one VJP for the batch)."""
    field = _field(8)
    velocity = _jax_velocity(field)
    rng = np.random.default_rng(9)
    noise, target = rng.normal(size=(2, 3, H, D)).astype(np.float32)
    delays, horizons, betas = (
        jnp.asarray([0, 2, 1]),
        jnp.asarray([3, 2, 5]),
        jnp.asarray([5.0, 2, 9]),
    )
    weights = rtc.prefix_weights(delays, horizons, H)
    batched = rtc.sample(velocity, noise, target, weights, num_steps=10, max_guidance_weight=betas)
    for i in range(3):
        single = _linear_sample(field, noise[i], target[i], delays[i], horizons[i], betas[i])
        np.testing.assert_allclose(batched[i], single, rtol=1e-5, atol=1e-5)


def test_scan_over_successive_chunks_matches_a_loop():
    """The runtime loop's shape: each chunk is guided by the last one shifted left by s."""
    field = _field(10)
    velocity = _jax_velocity(field)
    horizon_s = 3
    noises = np.random.default_rng(11).normal(size=(5, H, D)).astype(np.float32)
    delays = np.asarray([0, 1, 2, 1, 3])

    def next_chunk(chunk, inputs):
        noise, delay = inputs
        target = jnp.concatenate([chunk[horizon_s:], jnp.zeros((horizon_s, D))], axis=0)
        weights = rtc.prefix_weights(delay, horizon_s, H)
        new = rtc.sample(velocity, noise, target, weights, num_steps=10)
        return new, new

    first = jnp.zeros((H, D))
    _, scanned = jax.jit(lambda xs: jax.lax.scan(next_chunk, first, xs))((noises, delays))
    chunk = first
    for i in range(5):
        chunk, _ = jax.jit(next_chunk)(chunk, (noises[i], delays[i]))
        np.testing.assert_allclose(scanned[i], chunk, rtol=1e-5, atol=1e-5)


# ---- the real samplers -------------------------------------------------------------------------

TINY = models.get_config("tiny")
BATCH, TEXT_LEN = 2, 8


def _inputs(config, seed=0):
    rng = np.random.default_rng(seed)
    num_image = len(config.cameras) * config.tokens_per_camera
    shape = (BATCH, config.action_horizon, config.action_dim)
    return dict(
        image_tokens=jnp.asarray(rng.normal(size=(BATCH, num_image, config.width)), jnp.float32),
        image_mask=jnp.ones((BATCH, num_image), bool).at[1, -7:].set(False),
        text_tokens=jnp.asarray(rng.integers(1, 500, (BATCH, TEXT_LEN)), jnp.int32),
        text_mask=jnp.ones((BATCH, TEXT_LEN), bool).at[0, -3:].set(False),
        noise=jnp.asarray(rng.normal(size=shape), jnp.float32),
        prev_chunk=jnp.asarray(rng.normal(size=shape), jnp.float32),
    )


def _sample(config, params, inputs, guidance=None, **overrides):
    b = {**inputs, **overrides}
    return models.sample_actions(
        config, params, b["image_tokens"], b["image_mask"], None, b["text_tokens"],
        b["text_mask"], jax.random.key(0), noise=b["noise"], rtc=guidance,
    )  # fmt: skip


@pytest.fixture(scope="module")
def tiny_params():
    return random_params(TINY, seed=3)


RUNTIMES = {
    "reference": TINY.replace(runtime="reference"),
    "fast": TINY,
    "fast-unrolled": TINY.replace(euler_loop="unrolled"),
}


@pytest.mark.full_optimisation
@pytest.mark.parametrize(
    "name", ["reference", "fast", pytest.param("fast-unrolled", marks=pytest.mark.slow)]
)
def test_no_guidance_is_plain_sampling_bit_for_bit(name, tiny_params):
    config = RUNTIMES[name]
    inputs = _inputs(config)
    plain_actions, plain_attention = _sample(config, tiny_params, inputs)
    off = models.RTCGuidance(inputs["prev_chunk"], jnp.int32(0), jnp.int32(config.action_horizon))
    actions, attention = _sample(config, tiny_params, inputs, off)
    np.testing.assert_array_equal(actions, plain_actions)
    np.testing.assert_array_equal(attention, plain_attention)


def test_the_runtimes_agree_under_guidance(tiny_params):
    inputs = _inputs(TINY, seed=1)
    guidance = models.RTCGuidance(inputs["prev_chunk"], jnp.asarray([3, 1]), jnp.int32(4))
    fast = _sample(TINY, tiny_params, inputs, guidance)[0]
    reference = _sample(RUNTIMES["reference"], tiny_params, inputs, guidance)[0]
    plain = _sample(TINY, tiny_params, inputs)[0]
    assert np.abs(fast - plain).max() > 0.1  # the guidance did something
    np.testing.assert_allclose(reference, fast, rtol=0, atol=2e-5)


def test_a_batch_of_delays_is_each_example_on_its_own(tiny_params):
    """One VJP for the whole batch is exact: examples never mix in the action expert."""
    inputs = _inputs(TINY, seed=2)
    delays, horizons = jnp.asarray([3, 1]), jnp.asarray([4, 6])
    both = _sample(
        TINY, tiny_params, inputs, models.RTCGuidance(inputs["prev_chunk"], delays, horizons)
    )[0]
    for i in range(BATCH):
        one = {k: v[i : i + 1] for k, v in inputs.items()}
        guidance = models.RTCGuidance(one["prev_chunk"], delays[i], horizons[i])
        np.testing.assert_allclose(
            _sample(TINY, tiny_params, one, guidance)[0][0], both[i], rtol=0, atol=2e-5
        )


def test_sample_actions_compiles_once_for_every_delay(tiny_params):
    inputs = _inputs(TINY, seed=3)
    before = api.TRACES["sample_actions"]
    for delay, horizon_s, beta in ((0, 10, 5.0), (2, 4, 5.0), (4, 5, 1.0)):
        guidance = models.RTCGuidance(
            inputs["prev_chunk"], jnp.int32(delay), jnp.int32(horizon_s), jnp.float32(beta)
        )
        _sample(TINY, tiny_params, inputs, guidance)
    assert api.TRACES["sample_actions"] - before == 1


def test_sample_actions_refuses_guidance_that_does_not_fit(tiny_params):
    inputs = _inputs(TINY)
    chunk = inputs["prev_chunk"]
    bad = {
        "rtc.prev_chunk": models.RTCGuidance(chunk[:, :5], jnp.int32(1), jnp.int32(4)),
        "rtc.delay": models.RTCGuidance(chunk, jnp.float32(1.0), jnp.int32(4)),
        "rtc.execution_horizon": models.RTCGuidance(chunk, jnp.int32(1), jnp.ones(3, jnp.int32)),
        "rtc.schedule": models.RTCGuidance(chunk, jnp.int32(1), jnp.int32(4), schedule="linear"),
    }
    for name, guidance in bad.items():
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            _sample(TINY, tiny_params, inputs, guidance)


@pytest.fixture(scope="module")
def policy_cpu():
    config = models.get_config("policy_cpu")
    folder = shipped_checkpoint("policy_cpu")
    if folder is None:
        return config, random_params(config, seed=5)
    return config, models.load_openpi_params(folder, config)


@pytest.mark.full_optimisation  # XLA's optimiser makes the two programs' bits equal
def test_policy_cpu_without_guidance_is_plain_sampling_bit_for_bit(policy_cpu):
    config, params = policy_cpu
    inputs = _inputs(config, seed=4)
    plain = _sample(config, params, inputs)[0]
    off = models.RTCGuidance(inputs["prev_chunk"], jnp.int32(0), jnp.int32(config.action_horizon))
    np.testing.assert_array_equal(_sample(config, params, inputs, off)[0], plain)


def test_policy_cpu_guidance_pulls_the_frozen_translations_onto_the_previous_chunk(policy_cpu):
    """The trained policy, previous chunk = its own plain chunk moved by 0.3 on the 7 robot dims.

    Guidance can only move what the policy's distribution lets move: the end-effector translation
    (dims 0-2) follows Y, while rotations (never varied in the training data) and the gripper
    (at its +1 end already) do not. On random image tokens, so only the translation is asserted.
    """
    config, params = policy_cpu
    inputs = _inputs(config, seed=5)
    plain = _sample(config, params, inputs)[0]
    previous = plain.at[..., :7].add(0.3)
    delay = 3
    guidance = models.RTCGuidance(previous, jnp.int32(delay), jnp.int32(5))
    guided = _sample(config, params, inputs, guidance)[0]
    gap = np.abs(guided[:, :delay, :3] - previous[:, :delay, :3]).mean()
    assert gap < 0.5 * 0.3, gap


def test_tiny_guidance_pulls_the_frozen_actions_onto_the_previous_chunk(tiny_params):
    inputs = _inputs(TINY, seed=6)
    previous, delay = inputs["prev_chunk"], 3
    plain = _sample(TINY, tiny_params, inputs)[0]
    guided = _sample(TINY, tiny_params, inputs, models.RTCGuidance(previous, delay, 4))[0]
    gap_plain = np.abs(plain[:, :delay] - previous[:, :delay]).mean()
    gap_guided = np.abs(guided[:, :delay] - previous[:, :delay]).mean()
    assert gap_guided < 0.2 * gap_plain, (gap_guided, gap_plain)
