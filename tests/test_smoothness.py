"""The jerk of the executed commands (`depthcache_jax.smoothness`) against the formula written out
in NumPy, under `jit`, `lax.scan` and `vmap`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from depthcache_jax import smoothness
from depthcache_jax.sim.controller import POS_SCALE

DT = 0.05


def reference(actions: np.ndarray, boundary: np.ndarray) -> dict:
    """The sums written out: v = clip(nan→0)[0:3] · POS_SCALE / dt, j = ‖Δ²v‖ / dt² from the
    third step on; the boundary sum over the flagged steps among those."""
    v = np.clip(np.nan_to_num(actions.astype(np.float64)), -1, 1)[:, :3] * POS_SCALE / DT
    jerk = np.linalg.norm(v[2:] - 2 * v[1:-1] + v[:-2], axis=1) / DT**2
    flagged = boundary[2:]
    return {
        "jerk_sum": jerk.sum(),
        "jerk_steps": jerk.size,
        "boundary_sum": jerk[flagged].sum(),
        "boundaries": int(flagged.sum()),
    }


def run(actions, boundary):
    def one(state, step):
        action, first = step
        return smoothness.update(state, action, first, DT), None

    state, _ = jax.lax.scan(one, smoothness.init(), (actions, boundary))
    return state


def _episode(seed: int, steps: int = 23):
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.4, 1.4, (steps, 7)).astype(np.float32)  # some clip at ±1
    actions[rng.random(steps) < 0.2] = np.nan  # holds: no motion
    boundary = np.zeros(steps, bool)
    boundary[::5] = True  # a new chunk every 5 steps, the first at step 0 (no predecessors)
    return actions, boundary


@pytest.mark.parametrize("seed", [0, 1])
def test_sums_match_the_formula(seed):
    actions, boundary = _episode(seed)
    state = jax.jit(run)(actions, boundary)
    want = reference(actions, boundary)
    np.testing.assert_allclose(float(state.jerk_sum), want["jerk_sum"], rtol=1e-5)
    np.testing.assert_allclose(float(state.boundary_sum), want["boundary_sum"], rtol=1e-5)
    assert int(state.jerk_steps) == want["jerk_steps"]
    assert int(state.boundaries) == want["boundaries"] == 4  # steps 5, 10, 15, 20
    np.testing.assert_allclose(smoothness.boundary_jerk(state), want["boundary_sum"] / 4, rtol=1e-5)
    np.testing.assert_allclose(
        smoothness.mean_jerk(state), want["jerk_sum"] / want["jerk_steps"], rtol=1e-5
    )


def test_constant_acceleration_has_no_jerk_and_a_step_has_its_own():
    # v rising linearly: Δ²v = 0; then one jump of the command by 0.5 at step 6.
    actions = np.zeros((8, 7), np.float32)
    actions[:, 0] = 0.05 * np.arange(8)  # (below the ±1 clip throughout)
    actions[6:, 0] += 0.5
    state = run(actions, np.arange(8) == 6)
    jump = 0.5 * POS_SCALE / DT / DT**2  # Δ²v at step 6 (and −that at step 7)
    np.testing.assert_allclose(float(state.boundary_sum), jump, rtol=1e-5)
    np.testing.assert_allclose(float(state.jerk_sum), 2 * jump, rtol=1e-5)


def test_vmap_is_per_episode_and_empty_episodes_are_nan():
    episodes = [_episode(s, 12) for s in range(3)]
    actions = np.stack([a for a, _ in episodes])
    boundary = np.stack([b for _, b in episodes])
    states = jax.jit(jax.vmap(run))(actions, boundary)
    for index, (a, b) in enumerate(episodes):
        np.testing.assert_allclose(
            float(states.jerk_sum[index]), reference(a, b)["jerk_sum"], rtol=1e-5
        )
    assert smoothness.boundary_jerk(states).shape == (3,)
    fresh = smoothness.init()
    assert np.isnan(smoothness.mean_jerk(fresh)) and np.isnan(smoothness.boundary_jerk(fresh))
    # Two steps: no step has two predecessors yet.
    two = run(jnp.ones((2, 7)), jnp.array([True, True]))
    assert int(two.jerk_steps) == 0 and int(two.boundaries) == 0
