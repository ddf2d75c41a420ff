"""How smooth the executed control is: the jerk of the commanded end-effector motion.

Issue 37 asks for a smoothness figure of the closed loop, the jerk of the executed actions at
chunk boundaries: where the robot switches from one chunk (or from holding still) to the next,
a policy that re-plans inconsistently, or a loop that stops while the model thinks, jerks.

What is measured. Each executed action ``a`` commands an end-effector displacement of
``a[0:3] · POS_SCALE`` metres in one control step (`sim.controller`; a NaN component, the hold
action's, is no motion), so the commanded velocity is ``v_t = a_t[0:3] · POS_SCALE / dt``. Its
second difference over consecutive control steps is the jerk of the commanded position (third
difference)::

    j_t = (v_t − 2·v_{t−1} + v_{t−2}) / dt²        [m/s³]

`update` accumulates ``‖j_t‖`` over the episode's executed steps that have two predecessors in
the episode, and separately at the **chunk boundaries**: the first action a call executes from
its new chunk (after the wait, in every latency mode). The means are `mean_jerk` and
`boundary_jerk`. The clipping of set points to the hand (`controller.MAX_LEAD`) is left out: this
is what the loop commands, not the arm's measured motion.

The state is a small pytree carried by the closed loop's `rollout.ClockState`; `update` is pure
and works under `jit`, `vmap` and `lax.scan`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from depthcache_jax.sim.controller import POS_SCALE, sanitize_action


@struct.dataclass
class Smoothness:
    """The episode's running jerk sums (one environment).

    Attributes:
      recent: ``[2, 3]`` float32 the last two executed commanded velocities (m/s), newest last.
      seen: int32 executed control steps this episode, capped at 2 (how many of ``recent`` count).
      jerk_sum: float32 ``Σ ‖j_t‖`` over the steps with two predecessors (m/s³).
      jerk_steps: int32 how many steps ``jerk_sum`` holds.
      boundary_sum: float32 ``Σ ‖j_t‖`` over the chunk boundaries with two predecessors.
      boundaries: int32 how many boundaries ``boundary_sum`` holds.
    """

    recent: jax.Array
    seen: jax.Array
    jerk_sum: jax.Array
    jerk_steps: jax.Array
    boundary_sum: jax.Array
    boundaries: jax.Array


def init() -> Smoothness:
    """The `Smoothness` of an episode start: nothing executed yet."""
    zero, count = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
    return Smoothness(jnp.zeros((2, 3), jnp.float32), count, zero, count, zero, count)


def velocity(action: jax.Array, control_dt: float) -> jax.Array:
    """``[3]`` the commanded end-effector velocity (m/s) of one executed ``[7]`` action."""
    clean, _ = sanitize_action(action)
    return clean[0:3] * (POS_SCALE / control_dt)


def update(state: Smoothness, action: jax.Array, boundary, control_dt: float) -> Smoothness:
    """``state`` after one executed control step of ``action``; ``boundary``: a bool, the step
    is the first one of a call's new chunk."""
    v = velocity(action, control_dt)
    jerk = jnp.linalg.norm(v - 2.0 * state.recent[1] + state.recent[0]) / control_dt**2
    valid = state.seen >= 2
    at_boundary = valid & jnp.asarray(boundary, bool)
    return Smoothness(
        recent=jnp.stack([state.recent[1], v]),
        seen=jnp.minimum(state.seen + 1, 2),
        jerk_sum=state.jerk_sum + jnp.where(valid, jerk, 0.0),
        jerk_steps=state.jerk_steps + valid.astype(jnp.int32),
        boundary_sum=state.boundary_sum + jnp.where(at_boundary, jerk, 0.0),
        boundaries=state.boundaries + at_boundary.astype(jnp.int32),
    )


def mean_jerk(state: Smoothness) -> np.ndarray:
    """Host side: mean ``‖j‖`` over the episode's steps (m/s³; NaN with none), any batch shape."""
    return _mean(state.jerk_sum, state.jerk_steps)


def boundary_jerk(state: Smoothness) -> np.ndarray:
    """Host side: mean ``‖j‖`` at the episode's chunk boundaries (m/s³; NaN with none)."""
    return _mean(state.boundary_sum, state.boundaries)


def _mean(total, count) -> np.ndarray:
    total, count = np.asarray(total, np.float64), np.asarray(count)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)
