"""MJX tabletop scenes rendered to RGB-D in JAX, with tasks and scripted experts.

Public API::

    task = make("pick_place", resolution=224)          # also "stack", "sort", "perturb"
    state = jax.jit(task.reset)(jax.random.key(0))      # EnvState (a pytree)
    state = jax.jit(task.step)(state, action)           # action [7]: dxyz, droll, dpitch, dyaw, grip
    obs = jax.jit(task.observe)(state)                  # Observation: rgb/depth per camera, proprio
    done = task.success(state)
    chunk = expert("pick_place")(state, key)            # [10, 7] scripted action chunk
    rgb, depth = render(task, state.data, "third_person", 224)

Cameras, in observation order: ``third_person`` (static) and ``wrist`` (on the hand). Depth is
z-depth in metres along the optical axis. See `controller` for the action scaling.
"""

import contextlib
import io


def _import_mjx_quietly() -> None:
    """Imports ``mujoco.mjx`` without its ``Failed to import warp`` / ``mujoco_warp`` lines.

    MJX prints them (to stdout, with ``print``) whenever the optional NVIDIA Warp backend is not
    installed; we never use that backend, so on every import they only look like an error. Any
    other line MJX prints still goes through.
    """
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        import mujoco.mjx  # noqa: F401
    for line in buffer.getvalue().splitlines():
        if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
            print(line)


_import_mjx_quietly()

from depthcache_jax.sim.controller import ACTION_DIM, POS_SCALE, YAW_SCALE  # noqa: E402
from depthcache_jax.sim.experts import expert, rollout_expert  # noqa: E402
from depthcache_jax.sim.render import SensorModel, apply_sensor, camera_rays, render  # noqa: E402
from depthcache_jax.sim.scene import CAMERAS, CUBE_COLORS, Scene, load_scene  # noqa: E402
from depthcache_jax.sim.tasks import (  # noqa: E402
    STATE_Q01,
    STATE_Q99,
    TASK_NAMES,
    EnvState,
    Observation,
    Task,
    make,
    robot_state,
)

__all__ = [
    "ACTION_DIM",
    "CAMERAS",
    "CUBE_COLORS",
    "POS_SCALE",
    "STATE_Q01",
    "STATE_Q99",
    "TASK_NAMES",
    "YAW_SCALE",
    "EnvState",
    "Observation",
    "Scene",
    "SensorModel",
    "Task",
    "apply_sensor",
    "camera_rays",
    "expert",
    "load_scene",
    "make",
    "robot_state",
    "render",
    "rollout_expert",
]
