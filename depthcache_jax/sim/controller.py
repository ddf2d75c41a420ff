"""LIBERO-style 7-D end-effector delta actions executed by a position controller in JAX.

Action layout (float, each component in ``[-1, 1]``)::

    a[0:3]  end-effector delta x, y, z in the world frame; × `POS_SCALE` = metres per control step
    a[3:5]  delta roll, pitch: ignored (the Cartesian gripper has only a yaw joint)
    a[5]    delta yaw; × `YAW_SCALE` = radians per control step
    a[6]    gripper: -1 open, +1 closed (LIBERO's sign); the finger target is linear in between

Sanitising (`sanitize_action`): NaN components are treated as "no change" (zero motion, gripper
holds its current command), ±inf and out-of-range values are clipped to ``[-1, 1]``. The controller
integrates the deltas into the position actuators' set points (``data.ctrl``), clipped to the joint
ranges and to within `MAX_LEAD` of the measured position (anti wind-up when the hand is blocked).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float
from mujoco import mjx

from depthcache_jax.sim.scene import EE_HIGH, EE_LOW, FINGER_MAX

#: Metres per control step of a unit position action (0.3 m/s at 20 Hz).
POS_SCALE = 0.015
#: Radians per control step of a unit yaw action.
YAW_SCALE = 0.12
#: Largest distance (m) the position set point may lead the measured grasp point.
MAX_LEAD = 0.05
#: Action dimension.
ACTION_DIM = 7

# qpos / ctrl layout of the robot (checked against the model in tests).
QPOS_EE = slice(0, 3)
QPOS_YAW = 3
QPOS_FINGERS = slice(4, 6)


def sanitize_action(action: Float[Array, "7"]) -> tuple[Float[Array, "7"], jax.Array]:
    """Replace NaN by 0 and clip to ``[-1, 1]``.

    Returns:
      ``(action, nan_mask)``: the cleaned float32 action and a ``[7]`` bool mask of NaN entries
      (the gripper holds its command when ``nan_mask[6]``).
    """
    action = jnp.asarray(action, jnp.float32).reshape(ACTION_DIM)
    nan = jnp.isnan(action)
    return jnp.clip(jnp.where(nan, 0.0, action), -1.0, 1.0), nan


def gripper_target(g: jax.Array) -> jax.Array:
    """Per-finger half-aperture set point (m) for a gripper command ``g`` in ``[-1, 1]``."""
    return FINGER_MAX * (1.0 - g) * 0.5


def apply_action(data: mjx.Data, action: Float[Array, "7"]) -> mjx.Data:
    """Update the actuator set points (``data.ctrl``) from a 7-D action; no physics is stepped.

    Args:
      data: the current ``mjx.Data``.
      action: ``[7]`` raw action (sanitised here).

    Returns:
      ``data`` with new ``ctrl`` ``[6]`` = (x, y, z, yaw, finger_left, finger_right) set points.
    """
    action, nan = sanitize_action(action)
    ctrl = data.ctrl
    ee = data.qpos[QPOS_EE]
    pos = ctrl[0:3] + action[0:3] * POS_SCALE
    pos = jnp.clip(pos, ee - MAX_LEAD, ee + MAX_LEAD)
    pos = jnp.clip(pos, EE_LOW, EE_HIGH)
    yaw = data.qpos[QPOS_YAW]
    yaw_ctrl = jnp.clip(ctrl[3] + action[5] * YAW_SCALE, yaw - 0.3, yaw + 0.3)
    yaw_ctrl = jnp.clip(yaw_ctrl, -jnp.pi, jnp.pi)
    finger = jnp.where(nan[6], ctrl[4], gripper_target(action[6]))
    new_ctrl = jnp.concatenate([pos, yaw_ctrl[None], jnp.stack([finger, finger])])
    return data.replace(ctrl=new_ctrl.astype(ctrl.dtype))


def physics_steps(model: mjx.Model, data: mjx.Data, n_substeps: int) -> mjx.Data:
    """Advance ``n_substeps`` MJX physics steps (a `jax.lax.scan`, so it compiles once)."""

    def body(d, _):
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(body, data, None, length=n_substeps)
    return data


def control_step(
    model: mjx.Model, data: mjx.Data, action: Float[Array, "7"], n_substeps: int
) -> mjx.Data:
    """One control step: set points from ``action``, then ``n_substeps`` physics steps.

    If the physics produces a non-finite state (never seen with the scene's solver settings, but
    guarded so a bad step can never silently corrupt a rollout), the step is rejected: the previous
    state is kept with the new set points.
    """
    data = apply_action(data, action)
    new = physics_steps(model, data, n_substeps)
    ok = jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, data)
