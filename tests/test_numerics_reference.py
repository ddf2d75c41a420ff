"""The numeric helpers both model runtimes share, each against a formula written out in NumPy.

The fast-against-reference tests cannot see a bug in a helper the two runtimes share (sin and cos
swapped in the time embedding moves both outputs the same way), so each helper is held here to an
independent reference: the formula from openpi (``pi0.py``, ``gemma.py``, ``image_tools.py``,
``transforms.py``) in float64 NumPy, on small hand-made inputs chosen so that every constant
(epsilon, period, base) changes the value.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from depthcache_jax import models
from depthcache_jax.models import common as shared  # the helpers both runtimes share
from depthcache_jax.models import fast, gemma
from depthcache_jax.models.normalize import NormStats, normalize, unnormalize
from depthcache_jax.serve import observation

CONFIG = models.get_config("tiny")
RNG = np.random.default_rng(0)


# ---- the flow's time: sin-cos embedding, Euler times and update ---------------------------------


def _posemb_reference(time, width, min_period, max_period):
    """openpi ``posemb_sincos``: periods geometric from min to max, ``[sin | cos]`` of t·2π/period.

    The angle is formed in float32 as openpi forms it (up to 1571 rad at t = 1); sin and cos in
    float64. XLA's float32 sin of such angles is good to ~1e-4, hence the tests' 3e-4; a swap or
    a wrong period is off by O(1).
    """
    fraction = np.linspace(0.0, 1.0, width // 2)
    period = min_period * (max_period / min_period) ** fraction
    frequency = (1.0 / period * 2.0 * np.pi).astype(np.float32)
    angle = np.asarray(time, np.float32)[:, None] * frequency[None, :]
    angle = angle.astype(np.float64)
    return np.concatenate([np.sin(angle), np.cos(angle)], axis=-1)


def test_posemb_sincos_is_sin_then_cos_of_geometric_periods():
    time = np.asarray([0.0, 0.001, 0.37, 0.999, 1.0], np.float32)
    out = np.asarray(shared.posemb_sincos(jnp.asarray(time), 32, 4e-3, 4.0))
    assert out.shape == (5, 32) and out.dtype == np.float32
    np.testing.assert_allclose(out, _posemb_reference(time, 32, 4e-3, 4.0), atol=3e-4)
    # t = 0: the sin half is 0 and the cos half 1 (sin and cos in this order)
    np.testing.assert_array_equal(out[0, :16], 0.0)
    np.testing.assert_array_equal(out[0, 16:], 1.0)
    # the last frequency has period max_period: at t = 1 its angle is 2π / 4
    np.testing.assert_allclose(out[-1, 15], 1.0, atol=1e-6)
    np.testing.assert_allclose(out[-1, 31], 0.0, atol=1e-6)


def test_model_uses_openpis_time_periods_and_rope_base():
    config = models.get_config("pi05")
    assert (config.time_min_period, config.time_max_period) == (4e-3, 4.0)
    assert config.rope_max_wavelength == 10_000.0
    assert config.num_steps == 10


def test_euler_times_go_from_one_down_by_one_over_steps():
    for steps in (1, 3, 10):
        times = shared.euler_times(steps)
        assert times.dtype == np.float32 and times.shape == (steps,)
        np.testing.assert_allclose(times, 1.0 - np.arange(steps) / steps, atol=1e-6)


def test_euler_update_is_x_minus_v_over_steps():
    x = RNG.normal(size=(2, 3, 4)).astype(np.float32)
    v = RNG.normal(size=(2, 3, 4)).astype(np.float32)
    for steps in (1, 4, 10):
        out = np.asarray(shared.euler_update(jnp.asarray(x), jnp.asarray(v), steps))
        np.testing.assert_allclose(out, x - v / steps, rtol=1e-6, atol=1e-7)


def test_euler_integration_of_a_constant_velocity_lands_on_noise_minus_velocity():
    """Integrating ``dx/dt = v`` from t=1 to 0 with the shared steps gives ``x(1) - v``."""
    x = RNG.normal(size=(1, 2, 3)).astype(np.float32)
    v = RNG.normal(size=(1, 2, 3)).astype(np.float32)
    out = jnp.asarray(x)
    for _ in shared.euler_times(10):
        out = shared.euler_update(out, jnp.asarray(v), 10)
    np.testing.assert_allclose(out, x - v, atol=1e-5)


# ---- norms, RoPE, adaRMS --------------------------------------------------------------------------


def _rms_reference(x, scale=0.0):
    x = np.asarray(x, np.float64)
    return x / np.sqrt(np.mean(x**2, axis=-1, keepdims=True) + 1e-6) * (1.0 + scale)


def _small(shape, magnitude=1e-3):
    """Inputs with mean square ~1e-6, where an epsilon of 1e-6 moves the result by ~30 %."""
    return (RNG.normal(size=shape) * magnitude).astype(np.float32)


def test_rms_norm_has_epsilon_1e6_inside_the_root():
    for x in (RNG.normal(size=(2, 3, 8)).astype(np.float32), _small((2, 3, 8))):
        np.testing.assert_allclose(gemma._rms(jnp.asarray(x)), _rms_reference(x), rtol=1e-5)
    scale = RNG.normal(size=(8,)).astype(np.float32)
    x = _small((2, 3, 8))
    out, gate = gemma.RMSNorm().apply({"params": {"scale": jnp.asarray(scale)}}, jnp.asarray(x))
    assert gate is None
    np.testing.assert_allclose(out, _rms_reference(x, scale), rtol=1e-5, atol=1e-6)


def _layer_norm_reference(x, scale, bias):
    x = np.asarray(x, np.float64)
    mean = x.mean(axis=-1, keepdims=True)
    var = x.var(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + 1e-6) * scale + bias


def test_layer_norms_have_epsilon_1e6():
    """SigLIP's LayerNorm (flax ``epsilon=1e-6``) in both runtimes."""
    import flax.linen as nn

    scale = RNG.normal(size=(8,)).astype(np.float32)
    bias = RNG.normal(size=(8,)).astype(np.float32)
    params = {"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)}
    for x in (RNG.normal(size=(2, 5, 8)).astype(np.float32), _small((2, 5, 8))):
        want = _layer_norm_reference(x, scale, bias)
        np.testing.assert_allclose(
            fast._layer_norm(jnp.asarray(x), params, jnp.float32), want, rtol=1e-4, atol=1e-5
        )
        linen = nn.LayerNorm(epsilon=1e-6).apply({"params": params}, jnp.asarray(x))
        np.testing.assert_allclose(linen, want, rtol=1e-4, atol=1e-5)
    from depthcache_jax.models import siglip

    source = open(siglip.__file__).read()
    assert source.count("epsilon=1e-6") == 3  # two per block, one final (the linen runtime's)


def _rope_reference(x, positions, wavelength):
    """Split-half RoPE: pair i with i + H/2, angle position / wavelength^(2i/H)."""
    x = np.asarray(x, np.float64)
    half = x.shape[-1] // 2
    freq = wavelength ** (2.0 * np.arange(half) / x.shape[-1])
    angle = np.asarray(positions, np.float64)[..., None, None] / freq
    first, second = x[..., :half], x[..., half:]
    return np.concatenate(
        [
            first * np.cos(angle) - second * np.sin(angle),
            second * np.cos(angle) + first * np.sin(angle),
        ],
        axis=-1,
    )


def test_rope_rotates_split_halves_by_position_over_wavelength_powers():
    x = RNG.normal(size=(2, 5, 3, 8)).astype(np.float32)
    positions = np.asarray([[0, 1, 2, 7, 40], [3, 3, 9, 100, 1000]], np.int32)
    out = gemma.apply_rope(jnp.asarray(x), jnp.asarray(positions), 10_000.0)
    np.testing.assert_allclose(out, _rope_reference(x, positions, 10_000.0), rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(out[:, :1][0], x[:1, :1][0])  # position 0: unchanged
    # a relative rotation: q·k depends on the position difference only
    q, k = x[:1, :1], x[:1, 1:2]
    dots = [
        float(
            np.sum(
                np.asarray(gemma.apply_rope(jnp.asarray(q), jnp.asarray([[p + 3]]), 1e4))
                * np.asarray(gemma.apply_rope(jnp.asarray(k), jnp.asarray([[p]]), 1e4))
            )
        )
        for p in (0, 11)
    ]
    np.testing.assert_allclose(dots[0], dots[1], rtol=1e-4)


def test_ada_rms_norm_is_scale_shift_gate_of_a_dense_of_the_condition():
    width, cond_width = 8, 6
    x = _small((2, 3, width))
    cond = RNG.normal(size=(2, cond_width)).astype(np.float32)
    kernel = RNG.normal(size=(cond_width, 3 * width)).astype(np.float32)
    bias = RNG.normal(size=(3 * width,)).astype(np.float32)
    params = {"Dense_0": {"kernel": jnp.asarray(kernel), "bias": jnp.asarray(bias)}}
    out, gate = gemma.AdaRMSNorm().apply({"params": params}, jnp.asarray(x), jnp.asarray(cond))
    modulation = cond.astype(np.float64) @ kernel + bias
    scale, shift, want_gate = np.split(modulation[:, None, :], 3, axis=-1)
    np.testing.assert_allclose(out, _rms_reference(x) * (1 + scale) + shift, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(gate, np.broadcast_to(want_gate, (2, 1, width)), rtol=1e-5)
    # the fast runtime's adaRMS on a precomputed modulation
    mod = np.asarray(modulation, np.float32)[:, None, :]
    fast_out, fast_gate = fast._ada_norm(jnp.asarray(x), jnp.asarray(mod))
    np.testing.assert_allclose(fast_out, out, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(fast_gate, gate, rtol=1e-6)


def test_text_embeddings_are_scaled_by_sqrt_width():
    table = RNG.normal(size=(10, 16)).astype(np.float32)
    tokens = np.asarray([[0, 3, 9]], np.int32)
    out = gemma.embed_tokens(jnp.asarray(table), jnp.asarray(tokens), jnp.float32)
    np.testing.assert_allclose(out, table[tokens] * 4.0, rtol=1e-6)


def test_time_condition_is_swish_mlp_of_the_embedding():
    """pi0.5's time MLP in both runtimes: swish(out(swish(in(posemb(t)))))."""
    width = CONFIG.action_expert.width
    time = np.asarray([0.25, 0.9], np.float32)
    heads = {
        name: {
            "kernel": RNG.normal(size=(width, width)).astype(np.float32) * 0.3,
            "bias": RNG.normal(size=(width,)).astype(np.float32),
        }
        for name in ("time_mlp_in", "time_mlp_out")
    }
    swish = lambda z: z / (1.0 + np.exp(-z))
    emb = _posemb_reference(time, width, CONFIG.time_min_period, CONFIG.time_max_period)
    hidden = swish(emb @ heads["time_mlp_in"]["kernel"] + heads["time_mlp_in"]["bias"])
    want = swish(hidden @ heads["time_mlp_out"]["kernel"] + heads["time_mlp_out"]["bias"])
    from depthcache_jax.models import pi05

    jheads = jax.tree.map(jnp.asarray, heads)
    np.testing.assert_allclose(
        pi05._time_condition(CONFIG, jheads, jnp.asarray(time)), want, rtol=0, atol=1e-3
    )


# ---- images and normalisation ---------------------------------------------------------------------


def _client_resize_with_pad(image, height, width):
    """openpi-client ``image_tools.resize_with_pad`` (PIL bilinear, zero padding, floor offsets)."""
    pil = Image.fromarray(image)
    cur_width, cur_height = pil.size
    if (cur_width, cur_height) == (width, height):
        return image
    ratio = max(cur_width / width, cur_height / height)
    new_height, new_width = int(cur_height / ratio), int(cur_width / ratio)
    resized = pil.resize((new_width, new_height), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (width, height), 0)
    canvas.paste(
        resized, (max(0, int((width - new_width) / 2)), max(0, int((height - new_height) / 2)))
    )
    return np.asarray(canvas)


@pytest.mark.parametrize("shape", [(24, 40), (40, 24), (17, 31), (33, 32), (32, 32), (5, 90)])
def test_serving_resize_with_pad_is_openpi_clients(shape):
    image = RNG.integers(0, 256, (*shape, 3), dtype=np.uint8)
    out = observation.resize_with_pad(image, 32)
    assert out.dtype == np.uint8 and out.shape == (32, 32, 3)
    np.testing.assert_array_equal(out, _client_resize_with_pad(image, 32, 32))


def test_pad_box_is_the_truncated_aspect_fit_centred_with_floor_offsets():
    assert observation.pad_box(24, 40, 32) == (19, 32, 6, 0)
    assert observation.pad_box(40, 24, 32) == (32, 19, 0, 6)
    assert observation.pad_box(180, 320, 224) == (126, 224, 49, 0)
    assert observation.pad_box(32, 32, 32) == (32, 32, 0, 0)


@pytest.mark.parametrize("shape", [(24, 40), (40, 23), (32, 32)])
def test_model_resize_with_pad_centres_and_pads_with_minus_one(shape):
    """openpi's model-side ``resize_with_pad``: jax bilinear resize of the aspect fit, clip to
    [-1, 1], pad ``divmod(size - new, 2)`` before/after with -1."""
    image = RNG.uniform(-1.2, 1.2, (1, *shape, 3)).astype(np.float32)
    out = np.asarray(shared.resize_with_pad(jnp.asarray(image), 32, 32))
    ratio = max(shape[1] / 32, shape[0] / 32)
    new_h, new_w = int(shape[0] / ratio), int(shape[1] / ratio)
    top, left = (32 - new_h) // 2, (32 - new_w) // 2
    inner = jax.image.resize(jnp.asarray(image), (1, new_h, new_w, 3), "bilinear")
    want = np.full((1, 32, 32, 3), -1.0, np.float32)
    want[:, top : top + new_h, left : left + new_w] = np.clip(np.asarray(inner), -1, 1)
    if shape == (32, 32):
        want = image  # unchanged, not even clipped (openpi returns it as is)
    np.testing.assert_allclose(out, want, atol=1e-6)


def test_uint8_images_map_to_minus_one_one():
    image = np.asarray([[[[0, 255, 51]] * 32] * 32], np.uint8)
    out = np.asarray(shared.preprocess_image(CONFIG, jnp.asarray(image)))
    np.testing.assert_allclose(out[0, 0, 0], [-1.0, 1.0, 51 / 255 * 2 - 1], atol=1e-6)


def test_quantile_normalisation_is_openpis():
    q01 = np.asarray([-2.0, 0.0, 1.0], np.float32)
    q99 = np.asarray([2.0, 0.5, 1.0], np.float32)  # the last: a constant dim (q01 == q99)
    stats = NormStats(mean=np.zeros(3), std=np.ones(3), q01=q01, q99=q99)
    x = np.asarray([[-2.0, 0.25, 1.0, 7.0, -3.0], [2.0, 0.5, 3.0, 8.0, 9.0]], np.float32)
    out = np.asarray(normalize(x, stats))
    head = (x[:, :3].astype(np.float64) - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0
    np.testing.assert_allclose(out[:, :3], head, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(out[:, 3:], x[:, 3:])  # dims past the stats pass through
    np.testing.assert_allclose(out[0, :2], [-1.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(out[1, :2], [1.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(out[1, 2], 2.0 / 1e-6 * 2.0 - 1.0, rtol=1e-4)  # eps, not inf
    np.testing.assert_allclose(unnormalize(out, stats), x, rtol=1e-5, atol=1e-5)
    # jax arrays too
    np.testing.assert_allclose(normalize(jnp.asarray(x), stats), out, rtol=1e-6)
