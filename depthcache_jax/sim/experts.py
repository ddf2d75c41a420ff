"""Scripted experts: closed-loop state machines that read true object poses from the `EnvState`.

An expert is a pure function ``(state, key) -> actions [H, 7]`` (a LIBERO-style action chunk, see
`depthcache_jax.sim.controller`). It keeps no memory: the phase is recomputed from the state at every
call, so a caller may execute any prefix of the chunk (e.g. the first 5 of 10) and call again. The
chunk moves the controller's set point towards the phase's waypoint at up to full speed, predicting
the set point it will reach after each action, then holds.

Phases for the current stage (the first stage of the plan whose cube is not yet at its
destination, `depthcache_jax.sim.tasks.stage_done`):

1. gripper closed but not holding the stage's cube (just placed the previous one, or a failed
   grasp): hold position and open;
2. not holding it: rise to a safe height if low and far, move over the cube descending through a
   funnel (the height above the cube shrinks with the xy error, `_funnel`), close once centred;
3. holding it: lift to the carry height if low and far, move over the destination (a per-stage
   spot in the bin, or the top of the support cube) descending through the same funnel; the stage
   then counts as done and phase 1 releases it;
4. all stages done: open, then rise.

All tasks share this state machine because the plan (which cube goes where) is data in the state.

The expert never turns the hand (its yaw command is always 0). The open gripper (8 cm) takes a
4 cm cube at any yaw (its diagonal is 5.7 cm; the closing fingers square it up), so yaw alignment
is not needed: with the hand's yaw held, the expert still solves every task on every seed
(`experiments/results/experts.md`). An earlier expert turned to the cube's nearest face and gated
the descent on the yaw error; a vision policy trained on it did not learn the yaw (its output was
uncorrelated with the label) and stalled above the cube, held there by the yaw gate
(`experiments/results/diagnose_policy_pick_place.md`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from depthcache_jax.sim import controller
from depthcache_jax.sim.scene import BIN_CENTER, CUBE_HALF, load_scene
from depthcache_jax.sim.tasks import (
    DEST_BIN,
    OPEN_APERTURE,
    TASK_NAMES,
    EnvState,
    aperture,
    cube_positions,
    grasped,
    stage_done,
)

#: Grasp-point height while carrying a cube (m): its bottom clears the bin walls and a stacked cube.
CARRY_Z = 0.15
#: Height above a cube's centre from which the final descent starts (m).
APPROACH_DZ = 0.09
#: Grasp-point height (m) at which a cube is released into the bin.
BIN_RELEASE_Z = 0.035
#: Per-stage drop spots in the bin (offsets from its centre, m), so sorted cubes do not pile up.
BIN_SPOTS = np.array([[-0.035, -0.035], [0.035, 0.0], [-0.035, 0.035]], np.float32)
#: Centring tolerance (m) within which the gripper closes on a cube. Grasps still hold with the
#: hand a constant 1 cm off the cube's centre on every seed (2 cm: 78 %), so 1 cm leaves a policy
#: slack without costing the expert.
XY_TOL = 0.01
#: The descent funnel: the height above the goal scales with the xy error past ``XY_TOL / 2`` over
#: this span (m).
FUNNEL_XY = 0.02
#: Position error (m) at which the proportional expert's action saturates: the action is
#: ``clip(error / span)``, so it is linear within 5 cm of the waypoint and full speed beyond.
PROPORTIONAL_SPAN = 0.05
#: The first expert's span: one control step's full motion (`controller.POS_SCALE`, 1.5 cm), so
#: its actions were ±1 nearly everywhere (bang-bang) and jumped across phase boundaries.
BANG_BANG_SPAN = controller.POS_SCALE


def _funnel(xy_err):
    """Height fraction in ``[0, 1]`` above the goal: 0 once centred, 1 when far off.

    A descent that waits for a hard alignment threshold (the first expert's) is not imitable: a
    vision policy cannot tell 5 mm from 7 mm error, so its DAgger labels said "hover and nudge"
    forever. With a funnel, the label's height varies smoothly with the error.
    """
    return jnp.clip((xy_err - XY_TOL / 2) / FUNNEL_XY, 0.0, 1.0)


def _destination(pos, stage, dest):
    """``[3]`` where the grasp point of the carried cube goes: its bin spot, or on its support."""
    spot = jnp.asarray(BIN_CENTER) + jnp.asarray(BIN_SPOTS)[stage]
    support = pos[jnp.maximum(dest, 0)]
    return jnp.where(
        dest == DEST_BIN,
        jnp.concatenate([spot, jnp.array([BIN_RELEASE_Z])]),
        support + jnp.array([0.0, 0.0, 2 * CUBE_HALF + 0.004]),
    )


def _carry_target(ee, dest_pt):
    """Phase 3, carry: lift first when low and far; then fly over the destination while the
    height follows the funnel (descend as the xy error shrinks)."""
    d_err = jnp.linalg.norm(ee[:2] - dest_pt[:2])
    lift_first = (ee[2] < CARRY_Z - 0.02) & (d_err > FUNNEL_XY + XY_TOL)
    carry_s = _funnel(d_err)
    return jnp.where(
        lift_first,
        jnp.array([ee[0], ee[1], CARRY_Z]),
        jnp.concatenate([dest_pt[:2], (dest_pt[2] + carry_s * (CARRY_Z - dest_pt[2]))[None]]),
    )


def _approach_target(ee, cube):
    """Phase 2, approach, centre, descend: ``(target [3], close now)``."""
    o_err = jnp.linalg.norm(ee[:2] - cube[:2])
    approach_z = cube[2] + APPROACH_DZ
    aligned = o_err < XY_TOL
    rise_first = (ee[2] < approach_z - 0.02) & (o_err > FUNNEL_XY + XY_TOL)
    approach = jnp.where(
        rise_first,
        jnp.array([ee[0], ee[1], approach_z]),
        jnp.concatenate([cube[:2], (cube[2] + _funnel(o_err) * APPROACH_DZ)[None]]),
    )
    return approach, aligned & (jnp.abs(ee[2] - cube[2]) < 0.008)


def _waypoint(state: EnvState):
    """The current phase's (grasp-point target [3], gripper command)."""
    scene = load_scene()
    data = state.data
    ee = data.qpos[0:3]
    ap = aperture(data)
    pos = cube_positions(scene, data)
    done = stage_done(scene, state)
    held = grasped(scene, data)

    stage = jnp.argmax(~done)
    all_done = jnp.all(done)
    obj = jnp.maximum(state.plan_obj[stage], 0)
    dest = state.plan_dest[stage]
    cube = pos[obj]
    holding = held[obj]

    carry = _carry_target(ee, _destination(pos, stage, dest))
    approach, close_now = _approach_target(ee, cube)

    # Phase 1: the gripper is (partly) closed but holds nothing useful.
    o_err = jnp.linalg.norm(ee[:2] - cube[:2])
    closing_on_cube = (
        (o_err < 0.012) & (jnp.abs(ee[2] - cube[2]) < 0.012) & (ap > 2 * CUBE_HALF - 0.012)
    )
    is_open = ap > OPEN_APERTURE

    hold = ee
    target = jnp.where(
        all_done,
        jnp.where(is_open, jnp.array([ee[0], ee[1], 0.22]), hold),
        jnp.where(
            holding,
            carry,
            jnp.where(is_open, approach, jnp.where(closing_on_cube, cube, hold)),
        ),
    )
    grip = jnp.where(
        all_done,
        -1.0,
        jnp.where(
            holding,
            1.0,
            jnp.where(
                is_open, jnp.where(close_now, 1.0, -1.0), jnp.where(closing_on_cube, 1.0, -1.0)
            ),
        ),
    )
    return target, grip


def expert_chunk(
    state: EnvState, key: jax.Array, horizon: int = 10, span: float = PROPORTIONAL_SPAN
) -> Float[Array, "H 7"]:
    """The scripted expert's action chunk for one state (see the module docstring).

    Each position action is the saturated proportional law ``clip((waypoint - set point) /
    span, -1, 1)``, applied to the set point it predicts after the chunk's earlier actions: full
    speed far away, slowing geometrically (a fraction ``POS_SCALE / span`` of the error per step)
    within ``span`` of the waypoint. The labels are then a continuous function of the state
    wherever the waypoint is, which a flow policy can fit; ``span = BANG_BANG_SPAN`` is the
    first expert (±1 almost everywhere).

    Args:
      state: an `EnvState` of any task.
      key: PRNG key (unused: the expert is deterministic; kept for the policy signature).
      horizon: chunk length ``H``.
      span: position error (m) at which an action saturates (static or traced, > 0).

    Returns:
      ``[H, 7]`` float32 actions in ``[-1, 1]``.
    """
    del key
    target, grip = _waypoint(state)

    def one(pos, _):
        dpos = jnp.clip((target - pos) / span, -1.0, 1.0)
        action = jnp.concatenate([dpos, jnp.zeros(3), grip[None]])  # roll, pitch, yaw held
        return pos + dpos * controller.POS_SCALE, action.astype(jnp.float32)

    _, actions = jax.lax.scan(one, state.data.ctrl[0:3], None, length=horizon)
    return actions


def expert(
    name: str, horizon: int = 10, span: float = PROPORTIONAL_SPAN
) -> Callable[[EnvState, jax.Array], jax.Array]:
    """The scripted expert of task ``name`` as a pure ``(state, key) -> [horizon, 7]`` function.

    Every task uses the same closed-loop state machine (`expert_chunk`); the task's plan is read
    from the state, so the returned function works for states of that task (and in fact any task).
    ``span`` is the saturation distance of its proportional law (`PROPORTIONAL_SPAN`, or
    `BANG_BANG_SPAN` for the first expert).
    """
    if name not in TASK_NAMES:
        raise ValueError(f"expert: unknown task {name!r}; expected one of {TASK_NAMES}")
    if horizon < 1:
        raise ValueError(f"expert: horizon must be >= 1, got {horizon}")
    if not span > 0:
        raise ValueError(f"expert: span must be > 0 (metres), got {span}")

    def policy(state: EnvState, key: jax.Array) -> jax.Array:
        return expert_chunk(state, key, horizon, span)

    policy.__doc__ = f"Scripted expert for {name!r}: (state, key) -> [{horizon}, 7] actions."
    return policy


def rollout_expert(
    task,
    state: EnvState,
    num_steps: int,
    *,
    horizon: int = 10,
    execute: int = 5,
    key: jax.Array | None = None,
    span: float = PROPORTIONAL_SPAN,
    return_actions: bool = False,
):
    """Run the expert closed loop for ``num_steps`` control steps inside one `jax.lax.scan`.

    The expert is called every ``execute`` steps and the first ``execute`` actions of its chunk
    are executed (receding horizon), as a chunked policy would be. No images are rendered.

    Args:
      task: a `depthcache_jax.sim.tasks.Task`.
      state: initial `EnvState` (vmap this function for a batch).
      num_steps: control steps to run (static).
      horizon: chunk length requested from the expert.
      execute: actions executed per chunk (``<= horizon``).
      key: PRNG key passed to the expert (default: ``state.key``).
      span: the expert's saturation distance (`expert_chunk`).
      return_actions: also return the executed actions (static).

    Returns:
      ``(final_state, success_trace)`` with ``success_trace`` ``[num_steps]`` bool after each step;
      with ``return_actions``, ``(final_state, success_trace, actions [num_steps, 7])``.
    """
    if not 1 <= execute <= horizon:
        raise ValueError(f"rollout_expert: need 1 <= execute <= horizon, got {execute}, {horizon}")
    policy = expert(task.name, horizon, span)
    key = state.key if key is None else key

    def body(carry, t):
        st, chunk = carry
        chunk = jax.lax.cond(
            t % execute == 0, lambda: policy(st, jax.random.fold_in(key, t)), lambda: chunk
        )
        st = task.step(st, chunk[t % execute])
        return (st, chunk), (task.success(st), chunk[t % execute])

    init_chunk = jnp.zeros((horizon, controller.ACTION_DIM), jnp.float32)
    (state, _), (trace, actions) = jax.lax.scan(body, (state, init_chunk), jnp.arange(num_steps))
    return (state, trace, actions) if return_actions else (state, trace)
