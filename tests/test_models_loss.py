"""The flow-matching loss (`models.compute_loss`) against openpi's formula, written out.

openpi's ``Pi0.compute_loss``: ``t ~ Beta(1.5, 1) · 0.999 + 0.001``, ``x_t = t · noise + (1 − t) ·
actions``, ``u_t = noise − actions``, loss ``mean_A (v_t − u_t)²``. The first tests replace the
network by a known velocity field, so a wrong time schedule or interpolation fails in
milliseconds; the last ones run the tiny model and compare with the same formula by hand.
"""

import importlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from models_reference import random_params

from depthcache_jax import models

CONFIG = models.get_config("tiny")
# the module whose `joint_velocity` global `compute_loss` calls (wherever it lives)
LOSS_MODULE = importlib.import_module(models.compute_loss.__module__)


def _field(x_t, time):
    """A stand-in velocity ``v(x_t, t) = 0.5·x_t + t`` (depends on both, like the network)."""
    return 0.5 * np.asarray(x_t, np.float64) + np.asarray(time, np.float64)[:, None, None]


@pytest.fixture
def recorded(monkeypatch):
    """Replaces the network by `_field` and records what `compute_loss` fed it."""
    calls = {}

    def joint_velocity(config, params, image_tokens, image_mask, image_positions, text_tokens,
                       text_mask, x_t, time, *, image_sizes=None):  # fmt: skip
        calls.update(x_t=np.asarray(x_t), time=np.asarray(time))
        return jnp.asarray(_field(x_t, time), jnp.float32)

    monkeypatch.setattr(LOSS_MODULE, "joint_velocity", joint_velocity)
    return calls


def _loss(actions, key=0, **kwargs):
    batch = actions.shape[0]
    dummy = jnp.zeros((batch, 1, 1)), jnp.ones((batch, 1), bool)
    config = CONFIG.replace(action_dim=actions.shape[-1])
    return models.compute_loss(
        config, {}, *dummy, None, jnp.zeros((batch, 1), jnp.int32), jnp.ones((batch, 1), bool),
        jnp.asarray(actions), jax.random.key(key), **kwargs,
    )  # fmt: skip


def test_time_is_beta_one_and_a_half_one_squeezed_into_0001_1(recorded):
    count = 20_000
    _loss(np.zeros((count, 1, 2), np.float32), key=7)
    time = recorded["time"].astype(np.float64)
    assert time.shape == (count,)
    assert 0.001 <= time.min() and time.max() <= 1.0
    unit = np.sort((time - 0.001) / 0.999)
    # Beta(1.5, 1) has CDF u^1.5 and mean 0.6; Kolmogorov-Smirnov at the 0.1 % level
    empirical = np.arange(1, count + 1) / count
    assert np.abs(empirical - unit**1.5).max() < 1.95 / math.sqrt(count)
    assert abs(time.mean() - (0.6 * 0.999 + 0.001)) < 4 * math.sqrt(0.04 * 0.999**2 / count)


def test_time_is_an_exact_squeeze_of_the_beta_draw_on_its_own_key(recorded, monkeypatch):
    """The Beta(1.5, 1) draw, whatever it is, maps to ``0.999·b + 0.001`` (never below 0.001),
    and noise and time come from different keys (independent draws)."""
    keys = {}

    def beta(key, a, b, shape):
        keys["time"], keys["ab"] = np.asarray(jax.random.key_data(key)), (a, b)
        return jnp.asarray([0.0, 0.5, 1.0])[: shape[0]]

    def normal(key, shape, dtype=jnp.float32):
        keys["noise"] = np.asarray(jax.random.key_data(key))
        return jnp.ones(shape, dtype)

    monkeypatch.setattr(jax.random, "beta", beta)
    monkeypatch.setattr(jax.random, "normal", normal)
    _loss(np.zeros((3, 1, 2), np.float32))
    np.testing.assert_allclose(recorded["time"], [0.001, 0.5005, 1.0], rtol=1e-6)
    assert keys["ab"] == (1.5, 1.0)
    assert not np.array_equal(keys["time"], keys["noise"])


def test_noise_is_standard_normal_and_x_t_interpolates_it(recorded):
    actions = np.full((2000, 2, 3), 0.25, np.float32)
    _loss(actions, key=3)
    time = recorded["time"][:, None, None].astype(np.float64)
    noise = (recorded["x_t"] - (1.0 - time) * actions) / time
    assert abs(noise.mean()) < 0.02 and abs(noise.std() - 1.0) < 0.02


def test_x_t_target_and_loss_are_openpis_formula(recorded):
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(3, 4, 5)).astype(np.float32)
    noise = rng.normal(size=(3, 4, 5)).astype(np.float32)
    time = np.asarray([0.0, 0.3, 1.0], np.float32)
    loss = _loss(actions, noise=jnp.asarray(noise), time=jnp.asarray(time))
    t = time[:, None, None].astype(np.float64)
    x_t = t * noise + (1.0 - t) * actions
    np.testing.assert_allclose(recorded["x_t"], x_t, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(recorded["x_t"][0], actions[0])  # t = 0: the data
    np.testing.assert_array_equal(recorded["x_t"][2], noise[2])  # t = 1: the noise
    np.testing.assert_array_equal(recorded["time"], time)
    want = np.mean((_field(x_t, time) - (noise - actions)) ** 2, axis=-1)
    assert loss.shape == (3, 4)
    np.testing.assert_allclose(loss, want, rtol=1e-5)


def test_dim_weight_is_a_weighted_mean_over_action_dims(recorded):
    rng = np.random.default_rng(1)
    actions = rng.normal(size=(2, 3, 4)).astype(np.float32)
    noise = rng.normal(size=(2, 3, 4)).astype(np.float32)
    time = np.asarray([0.2, 0.7], np.float32)
    weight = np.asarray([1.0, 1.0, 0.5, 0.0], np.float32)
    loss = _loss(actions, noise=jnp.asarray(noise), time=jnp.asarray(time),
                 dim_weight=jnp.asarray(weight))  # fmt: skip
    t = time[:, None, None].astype(np.float64)
    error = (_field(t * noise + (1 - t) * actions, time) - (noise - actions)) ** 2
    np.testing.assert_allclose(loss, (error * weight).sum(-1) / weight.sum(), rtol=1e-5)
    with pytest.raises(ValueError, match="dim_weight"):
        _loss(actions, dim_weight=jnp.ones(3))


# ---- the tiny model ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(2)
    count, tokens = 2, 2 * CONFIG.tokens_per_camera
    image_mask = np.ones((count, tokens), bool)
    image_mask[1, -5:] = False
    text_mask = np.zeros((count, 8), bool)
    text_mask[0, :5], text_mask[1, :8] = True, True
    shape = (count, CONFIG.action_horizon, CONFIG.action_dim)
    return dict(
        params=random_params(CONFIG, seed=5),
        image_tokens=jnp.asarray(rng.normal(size=(count, tokens, CONFIG.width)), jnp.float32),
        image_mask=jnp.asarray(image_mask),
        text_tokens=jnp.asarray(rng.integers(1, CONFIG.vocab_size, (count, 8)), jnp.int32),
        text_mask=jnp.asarray(text_mask),
        actions=rng.uniform(-1, 1, shape).astype(np.float32),
        noise=rng.normal(size=shape).astype(np.float32),
        time=np.asarray([0.15, 0.8], np.float32),
    )


@pytest.mark.parametrize("runtime", ["fast", "reference"])
def test_tiny_model_loss_is_the_formula_on_its_own_velocity(batch, runtime):
    config = CONFIG.replace(runtime=runtime)
    b = batch
    inputs = (b["params"], b["image_tokens"], b["image_mask"], None, b["text_tokens"],
              b["text_mask"])  # fmt: skip
    loss = models.compute_loss(
        config, *inputs, jnp.asarray(b["actions"]), jax.random.key(0),
        noise=jnp.asarray(b["noise"]), time=jnp.asarray(b["time"]),
    )  # fmt: skip
    t = b["time"][:, None, None]
    x_t = t * b["noise"] + (1.0 - t) * b["actions"]
    velocity = LOSS_MODULE.joint_velocity(config, *inputs, jnp.asarray(x_t), jnp.asarray(b["time"]))
    want = np.mean((np.asarray(velocity, np.float64) - (b["noise"] - b["actions"])) ** 2, -1)
    np.testing.assert_allclose(loss, want, rtol=1e-5)
    # the check can fail: the reversed interpolation gives another loss
    reversed_x_t = t * b["actions"] + (1.0 - t) * b["noise"]
    other = LOSS_MODULE.joint_velocity(
        config, *inputs, jnp.asarray(reversed_x_t), jnp.asarray(b["time"])
    )
    other = np.mean((np.asarray(other, np.float64) - (b["noise"] - b["actions"])) ** 2, -1)
    assert np.abs(other - want).max() > 1e-3 * np.abs(want).max()
