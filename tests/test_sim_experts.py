"""The scripted expert's proportional law against its formula, written out; its smoothness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from depthcache_jax import sim
from depthcache_jax.sim import controller
from depthcache_jax.sim.experts import (
    BANG_BANG_SPAN,
    PROPORTIONAL_SPAN,
    _waypoint,
    expert_chunk,
)

HORIZON = 10


@pytest.fixture(scope="module")
def state():
    return jax.jit(sim.make("pick_place", resolution=16).reset)(jax.random.key(5))


def _with_setpoint(state, setpoint):
    ctrl = state.data.ctrl.at[0:3].set(setpoint)
    return state.replace(data=state.data.replace(ctrl=ctrl))


def numpy_chunk(target, setpoint, grip, span, horizon=HORIZON):
    """The saturated proportional law step by step: a_k = clip((target - p_k) / span),
    p_{k+1} = p_k + a_k · POS_SCALE; roll, pitch and yaw 0; the gripper command throughout."""
    actions, pos = [], np.asarray(setpoint, np.float64)
    for _ in range(horizon):
        move = np.clip((np.asarray(target) - pos) / span, -1, 1)
        actions.append(np.concatenate([move, [0, 0, 0], [grip]]))
        pos = pos + move * controller.POS_SCALE
    return np.asarray(actions)


@pytest.mark.parametrize("span", [PROPORTIONAL_SPAN, BANG_BANG_SPAN])
def test_chunk_is_the_proportional_law(state, span):
    target, grip = jax.device_get(_waypoint(state))
    for offset in ([0.02, -0.01, 0.005], [0.2, 0.0, -0.1], [0.0, 0.0, 0.0]):
        setpoint = target - np.asarray(offset, np.float32)
        ours = expert_chunk(_with_setpoint(state, setpoint), jax.random.key(0), HORIZON, span)
        expected = numpy_chunk(target, setpoint, float(grip), span)
        np.testing.assert_allclose(ours, expected, rtol=0, atol=2e-5)


def test_proportional_labels_change_gradually_where_bang_bang_jumps(state):
    """Sliding the set point through the waypoint along x, 1 mm at a time: the proportional
    label changes by at most 1 mm / span per mm (0.02), the first expert's by 1 / 15 mm."""
    target, _ = jax.device_get(_waypoint(state))
    shifts = np.linspace(-0.06, 0.06, 121, dtype=np.float32)
    setpoints = target[None] + shifts[:, None] * np.array([1, 0, 0], np.float32)

    def first_x(span):
        one = lambda p: expert_chunk(_with_setpoint(state, p), jax.random.key(0), HORIZON, span)
        return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(setpoints)))[:, 0, 0]

    smooth, sharp = first_x(PROPORTIONAL_SPAN), first_x(BANG_BANG_SPAN)
    assert np.abs(np.diff(smooth)).max() <= 0.001 / PROPORTIONAL_SPAN + 1e-4
    assert np.abs(np.diff(sharp)).max() > 0.9 * 0.001 / BANG_BANG_SPAN
    # proportional within the span, saturated beyond it
    assert smooth[0] == 1.0 and smooth[-1] == -1.0
    np.testing.assert_allclose(smooth[60 - 20], 0.02 / PROPORTIONAL_SPAN, atol=1e-4)
    assert np.mean(np.abs(sharp) == 1.0) > 2 * np.mean(np.abs(smooth) == 1.0)


def test_span_must_be_positive():
    with pytest.raises(ValueError, match="span must be > 0"):
        sim.expert("pick_place", span=0.0)
