"""The closed loop in one pure function: render → encode → compress → act → step physics.

`rollout` runs a whole episode (or several, with auto-reset) inside one ``lax.scan``; one scan
iteration is one *model call*:

1. render both cameras of the MJX scene (RGB + depth) and encode the RGB images with the model's
   SigLIP (`models.encode_images`);
2. build the compressor's `Frame` from the tokens, the primary camera's depth, the *previous*
   call's attention and action chunk, and whether the gripper carries a cube; `compressor.step`;
3. run `models.sample_actions` on the masked fixed-capacity tokens (all N slots, the compressor's
   mask; position ids = each token's representative patch index, or openpi's cumsum rule);
4. map the model's text→image attention back to the N slots by position (it feeds the next Frame),
   keep the first 7 action dims (LIBERO layout) and execute the first ``execute`` of the H actions
   (openpi's LIBERO habit), stepping MJX after each;
5. auto-reset (brax style): when the episode succeeded or ran out of calls (or of simulated time),
   env state, compressor state, attention and chunk become ``where(done, fresh, current)`` with a
   fresh, differently seeded scene.

The world does not wait for the model (issue 28): with ``LoopConfig.latency_mode`` ``"sync"``,
``"async"`` or ``"rtc"``, each call costs ``d`` control steps of simulated time
(`depthcache_jax.latency`: a fixed number of steps, a latency in ms, or ms linear in the tokens),
during which the world keeps going, before the call's own actions:

* ``"sync"`` (openpi's LIBERO runner on a real clock): the robot holds still while it waits (the
  hold action is all NaN, the controller's "no change": set points and gripper command stay);
* ``"async"`` (real deployments, RTC's naive baseline): the robot keeps executing the previous
  chunk from where it stopped, then executes the new chunk from index ``d`` (its first ``d``
  actions were meant for the time already spent waiting). Where the previous chunk runs out, and
  past the new chunk's end (``d + execute > H``), the robot holds, as in ``"sync"``; at an
  episode start there is no previous chunk, so the first wait holds;
* ``"rtc"`` (Real-Time Chunking, paper Algorithm 1, `models.rtc`): the robot keeps executing the
  previous chunk while it waits, as in ``"async"``, and the new chunk is sampled with RTC's
  guidance towards what the robot executes meanwhile (`rtc_guidance`: the previous chunk from the
  cursor on, aligned so that the new chunk's position ``i`` is the action executed ``i`` steps
  after the observation; ``d`` frozen, a soft overlap after it). The robot then executes the new
  chunk's positions ``d .. execute − 1``, so the next observation comes ``max(execute, d)``
  control steps after this one: ``execute`` is RTC's execution horizon ``s``, the control steps
  between two calls' observations, and the robot never waits while ``d <= s <= H − d``. At an
  episode start nothing is queued: the robot holds for ``d`` steps and executes
  ``chunk[0:execute]``, as in ``"sync"``.

``d`` is data (`latency.Latency` in the `LoopState`, or given per call), so one compile serves
every latency; ``d = 0`` gives the ``"off"`` loop (the frozen world) bit for bit in ``"sync"`` and
``"async"``, and in ``"rtc"`` wherever the guidance's mask is zero: with ``rtc_schedule="zeros"``
(tested), or with ``execute = H`` (the same mask, not tested). With the default soft mask a later
call is still pulled towards the overlap of the previous chunk, as the paper's is. An episode's
budget is in simulated time as well: it ends once the sim has run ``episode_calls · execute``
control steps, so a slower model gets fewer calls. Each record carries the sim's step counter, the
call's ``d`` and the episode's event steps (push, grasp after the push, success): `episode_stats`
turns them into completion and recovery times in simulated seconds.

The identity compressor (``compressors.get("identity")``) gives the uncompressed reference in the
same code path; FastV (kind ``"model"``) prunes inside the model via its prune hook.

Everything is a pytree and `jax.vmap` over keys runs many environments (different seeds → different
initial scenes) with results equal to a loop over them.

Example:
  >>> cfg = make_loop_config("pick_place", policy_small.get_config(), "depthcache")  # doctest: +SKIP
  >>> params = models.init_params(cfg.model, jax.random.key(0))                      # doctest: +SKIP
  >>> text = instruction_tokens(cfg)                                                 # doctest: +SKIP
  >>> state, records = jax.jit(rollout, static_argnums=0)(cfg, params, text, key)    # doctest: +SKIP
  >>> batched = jax.vmap(rollout, in_axes=(None, None, None, 0))                     # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from depthcache_jax import compressors, latency, models, sim, smoothness
from depthcache_jax.compressors import MODEL, Compressor
from depthcache_jax.config import (
    AUXILIARY,
    PRIMARY,
    ViewSpec,
    check_bool,
    check_choice,
    check_float,
    check_int,
)
from depthcache_jax.diagnostics import diagnose
from depthcache_jax.model_call import CallSpec, call_model, make_frame
from depthcache_jax.models import rtc
from depthcache_jax.types import Frame

#: LIBERO action layout: the sim executes the first 7 dims of the model's (padded) action vector.
SIM_ACTION_DIM = 7
#: Latency modes of the loop (`LoopConfig.latency_mode`, module docstring).
LATENCY_MODES = ("off", "sync", "async", "rtc")
#: Sim camera → model camera, in observation order.
CAMERA_MAP = {"third_person": "base_0_rgb", "wrist": "left_wrist_0_rgb"}


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of the closed loop (hashable: pass as a static argument).

    Attributes:
      task: the `sim.Task` (its resolution is the render size of both cameras).
      model: the policy's `models.ModelConfig` (cameras ``base_0_rgb``, ``left_wrist_0_rgb``).
      compressor: a `compressors.Compressor` whose views match the model's patch grid and width.
      num_calls: model calls per `rollout` (the scan length).
      execute: actions executed per call, the first k of the model's H (openpi's LIBERO: 5 of 10).
      episode_calls: calls per episode before a forced reset; default ⌈task.max_steps / execute⌉.
      positions: image position ids: ``"patch"`` (each token's representative patch index in the
        concatenated cameras: a valid token keeps its uncompressed id) or ``"cumsum"`` (openpi's
        cumsum(mask) − 1).
      proportional_attention: add log(size) to merged tokens' attention logits (ToMe); default off.
      latency_mode: ``"off"`` (the world waits for the model: today's loop), ``"sync"`` (the robot
        holds still for the call's ``d`` control steps), ``"async"`` (it keeps executing the
        previous chunk) or ``"rtc"`` (it keeps executing the previous chunk, and the new chunk is
        inpainted onto it: Real-Time Chunking); see the module docstring. ``d`` itself is data
        (`latency.Latency`).
      rtc_schedule: the ``"rtc"`` mode's soft mask (`models.rtc.prefix_weights`): ``"exp"`` (the
        paper's, default) or ``"zeros"`` (hard masking: only the ``d`` frozen actions).
      rtc_max_guidance_weight: the ``"rtc"`` mode's guidance cap β (default 5, the paper's).
    """

    task: Any
    model: Any
    compressor: Compressor
    num_calls: int
    execute: int = 5
    episode_calls: int | None = None
    positions: Literal["patch", "cumsum"] = "patch"
    proportional_attention: bool = False
    latency_mode: Literal["off", "sync", "async", "rtc"] = "off"
    rtc_schedule: Literal["exp", "zeros"] = "exp"
    rtc_max_guidance_weight: float = rtc.DEFAULT_MAX_GUIDANCE_WEIGHT

    def __post_init__(self):
        owner = "LoopConfig"
        horizon = self.model.action_horizon
        if not isinstance(self.compressor, Compressor):
            raise ValueError(
                f"{owner}.compressor: expected a compressors.Compressor, got "
                f"{type(self.compressor).__name__} (make_loop_config takes a registry name)"
            )
        check_int(owner, "execute", self.execute, 1)
        if self.execute > horizon:
            raise ValueError(
                f"{owner}.execute: need 1 <= execute <= H={horizon}, got {self.execute}"
            )
        check_int(owner, "num_calls", self.num_calls, 1)
        check_int(owner, "episode_calls", self.episode_calls, 1, optional=True)
        check_choice(owner, "positions", self.positions, ("patch", "cumsum"))
        check_bool(owner, "proportional_attention", self.proportional_attention)
        check_choice(owner, "latency_mode", self.latency_mode, LATENCY_MODES)
        check_choice(owner, "rtc_schedule", self.rtc_schedule, rtc.SCHEDULES)
        check_float(owner, "rtc_max_guidance_weight", self.rtc_max_guidance_weight, 0.0)
        if self.latency_mode == "rtc" and self.model.action_dim < SIM_ACTION_DIM:
            raise ValueError(
                f"{owner}.latency_mode 'rtc': the model's action_dim {self.model.action_dim} is "
                f"below the sim's {SIM_ACTION_DIM} dims the guidance pins"
            )
        views = self.compressor.views
        grid = self.model.vision.image_size // self.model.vision.patch_size
        for view in views:
            if view.grid != (grid, grid) or view.token_dim != self.model.width:
                raise ValueError(
                    f"LoopConfig: compressor view {view.name!r} has grid {view.grid} and width "
                    f"{view.token_dim}; the model gives ({grid}, {grid}) x {self.model.width}"
                )
        if self.compressor.kind == MODEL:
            layer = getattr(self.compressor.config, "prune_layer", None)
            if layer is not None and not 1 <= layer < self.model.depth:
                raise ValueError(
                    f"LoopConfig: compressor {self.compressor.name!r} prunes after layer {layer}; "
                    f"the {self.model.depth}-layer model {self.model.name!r} needs "
                    f"1 <= prune_layer < {self.model.depth} (compressors.fastv.fit_prune_layer "
                    "clips it)"
                )
        if tuple(v.name for v in views) != tuple(self.model.cameras):
            raise ValueError(
                f"LoopConfig: compressor views {[v.name for v in views]} != model cameras "
                f"{list(self.model.cameras)}"
            )

    @property
    def calls_per_episode(self) -> int:
        if self.episode_calls is not None:
            return self.episode_calls
        return -(-self.task.max_steps // self.execute)

    @property
    def num_tokens(self) -> int:
        return sum(v.num_patches for v in self.compressor.views)


def loop_views(model, resolution: int) -> tuple[ViewSpec, ...]:
    """Compressor views for ``model``'s cameras: primary with depth at ``resolution``, wrist without."""
    grid = model.vision.image_size // model.vision.patch_size
    views = []
    for index, name in enumerate(model.cameras):
        if index == 0:
            views.append(ViewSpec(name, PRIMARY, (grid, grid), model.width, (resolution,) * 2))
        else:
            views.append(ViewSpec(name, AUXILIARY, (grid, grid), model.width, None))
    return tuple(views)


def make_loop_config(
    task: str | Any,
    model,
    compressor: str | Compressor = "depthcache",
    *,
    num_calls: int | None = None,
    resolution: int | None = None,
    max_steps: int | None = None,
    **overrides,
) -> LoopConfig:
    """A `LoopConfig` with the compressor's views built from the model's layout.

    Args:
      task: a task name (`sim.TASK_NAMES`) or a `sim.Task`.
      model: the policy's `ModelConfig`.
      compressor: a registry name (``"depthcache"``, ``"identity"``, ``"fastv"``, ...) or a
        `Compressor` (its views are replaced to match the model).
      num_calls: scan length; default one episode.
      resolution: render size; default the model's image size.
      max_steps: episode length in control steps (default the task's).
      **overrides: further `LoopConfig` fields (``execute``, ``positions``, ...).
    """
    resolution = model.vision.image_size if resolution is None else resolution
    if isinstance(task, str):
        task = sim.make(task, resolution=resolution, max_steps=max_steps)
    resolution = task.resolution[0]
    views = loop_views(model, resolution)
    if isinstance(compressor, str):
        compressor = compressors.get(compressor, views=views)
    else:
        compressor = compressor.replace(views=views)
    cfg = LoopConfig(task=task, model=model, compressor=compressor, num_calls=1, **overrides)
    return dataclasses.replace(cfg, num_calls=num_calls or cfg.calls_per_episode)


def instruction_tokens(cfg: LoopConfig, tokenizer=None, task=None) -> tuple[jax.Array, jax.Array]:
    """``(text_tokens [L], text_mask [L])`` of the instruction of ``task`` (default ``cfg.task``;
    built-in tokenizer)."""
    tokenizer = models.BuiltinTokenizer() if tokenizer is None else tokenizer
    task = loop_task(cfg, task)
    tokens, mask = models.prompt_template(
        tokenizer, task.instruction, cfg.model.state_tokens, cfg.model.max_token_len
    )
    return jnp.asarray(tokens, jnp.int32), jnp.asarray(mask, bool)


#: The sim robot's state statistics (`sim.STATE_Q01` / `STATE_Q99`, openpi's quantile norm): what
#: a state-conditioned policy's prompt is normalised with, in the loop, in training and (as the
#: checkpoint's ``norm_stats.json``) in the server.
SIM_STATE_STATS = models.NormStats(
    mean=np.zeros(8, np.float32), std=np.ones(8, np.float32), q01=sim.STATE_Q01, q99=sim.STATE_Q99
)


def prompt_state(model, env: sim.EnvState) -> jax.Array:
    """``[model.state_tokens]`` the robot's state in ``env`` as the prompt reads it: the first
    dims of `sim.robot_state`, quantile-normalised with `SIM_STATE_STATS` (``[0]`` for a model
    without state tokens; ``env`` is then not read)."""
    if not model.state_tokens:
        return jnp.zeros((0,), jnp.float32)
    state = sim.robot_state(sim.tasks.proprio(env.data))
    return models.normalize(state, SIM_STATE_STATS)[: model.state_tokens]


def prompt_text(model, text, env: sim.EnvState) -> tuple[jax.Array, jax.Array]:
    """The call's prompt: ``text`` (`instruction_tokens`) with `prompt_state` written in by
    `models.write_state`; ``text`` itself for a model without state tokens."""
    if not model.state_tokens:
        return text
    return models.write_state(*text, prompt_state(model, env))


@struct.dataclass
class TaskSpec:
    """One environment's task as data: one compiled loop serves every task of the scene.

    The tasks of `sim` differ only in their plan, the push switch and the episode length (their
    step, observe and success code is shared, and the plan travels in the `sim.EnvState`), so
    passing a `TaskSpec` per environment (``vmap`` over it, with each task's instruction as the
    ``text``) evaluates several tasks in one compile. Build with `task_spec`.

    Attributes:
      plan_obj: ``[3]`` int32 cube index per stage (``-1`` unused).
      plan_dest: ``[3]`` int32 destination per stage (``-1`` bin, ``k`` on cube ``k``).
      perturb: bool, the one-off push is armed.
      episode_calls: int32 model calls per episode before a forced reset; with a latency
        (``LoopConfig.latency_mode``) also at most ``episode_calls · execute`` control steps of
        simulated time (the frozen loop's episode length), so a slower model gets fewer calls.
    """

    plan_obj: jax.Array
    plan_dest: jax.Array
    perturb: jax.Array
    episode_calls: jax.Array


def loop_task(cfg: LoopConfig, task=None):
    """``task`` as a `sim.Task` that the loop of ``cfg`` can run: a `sim.Task` is checked, a task
    name is built like ``cfg.task`` (resolution, sensor, shadows, substeps; the task's own default
    length), None is ``cfg.task``.

    Raises:
      ValueError: ``task`` renders or simulates differently from ``cfg.task`` (resolution, sensor,
        shadows, substeps or cameras): one compiled loop cannot serve both.
    """
    if task is None:
        return cfg.task
    if isinstance(task, str):
        base = cfg.task
        task = sim.make(
            task,
            resolution=base.resolution,
            sensor=base.sensor,
            shadows=base.shadows,
            n_substeps=base.n_substeps,
        )
    shared = ("resolution", "sensor", "shadows", "n_substeps", "cameras")
    for name in shared:
        mine, base = getattr(task, name), getattr(cfg.task, name)
        if mine != base:
            raise ValueError(
                f"loop_task: task {task.name!r} has {name}={mine!r}, the loop's task "
                f"{cfg.task.name!r} has {base!r}; one compiled loop needs them equal"
            )
    return task


def task_spec(cfg: LoopConfig, task=None) -> TaskSpec:
    """The `TaskSpec` of ``task`` (`loop_task`: a `sim.Task`, a task name, or None for
    ``cfg.task``) in the loop of ``cfg``: its episode lasts ``⌈task.max_steps / cfg.execute⌉``
    calls (``cfg.episode_calls`` when set; with a latency, at most that many times
    ``cfg.execute`` control steps of simulated time).

    Raises:
      ValueError: from `loop_task`, for a task the loop cannot render.
    """
    task = loop_task(cfg, task)
    calls = cfg.episode_calls or -(-task.max_steps // cfg.execute)
    return TaskSpec(
        plan_obj=jnp.asarray(task.plan_obj, jnp.int32),
        plan_dest=jnp.asarray(task.plan_dest, jnp.int32),
        perturb=jnp.asarray(task.perturb, bool),
        episode_calls=jnp.asarray(calls, jnp.int32),
    )


@struct.dataclass
class ClockState:
    """Simulated-time book-keeping of one environment: the latency and the episode's events.

    Event steps are the sim's step counter (``EnvState.step``, control steps since the episode's
    reset) right after the control step where the event first happened; ``-1``: not (yet).

    Attributes:
      latency: the environment's `latency.Latency` (kept across episodes).
      cursor: int32 index in the loop's last chunk of the next action the robot would execute
        (``"async"`` and ``"rtc"`` resume there while they wait; ``"rtc"`` inpaints the next
        chunk onto the actions from there on); ``H`` at an episode start (nothing queued).
      push_step: int32, the perturbation fired (``perturb`` only).
      grasp_step: int32, the pushed cube was first held after the push.
      success_step: int32, the task was first solved.
      smooth: the episode's `smoothness.Smoothness` (the jerk of the executed commands so far).
    """

    latency: latency.Latency
    cursor: jax.Array
    push_step: jax.Array
    grasp_step: jax.Array
    success_step: jax.Array
    smooth: smoothness.Smoothness


def init_clock(cfg: LoopConfig, lat: latency.Latency | None = None) -> ClockState:
    """The `ClockState` of an episode start (``lat`` default `latency.zero`)."""
    never = jnp.asarray(-1, jnp.int32)
    return ClockState(
        latency=latency.zero() if lat is None else lat,
        cursor=jnp.asarray(cfg.model.action_horizon, jnp.int32),
        push_step=never,
        grasp_step=never,
        success_step=never,
        smooth=smoothness.init(),
    )


@struct.dataclass
class LoopState:
    """The closed loop's carry (one environment; ``vmap`` adds a batch axis).

    Attributes:
      env: the `sim.EnvState`.
      compressor: the compressor's state.
      attention: ``[N]`` the last model call's attention per slot (zeros at an episode start).
      chunk: ``[H, 7]`` the last predicted action chunk (zeros at an episode start).
      key: the environment's PRNG key (episode seeds and sampling noise derive from it).
      episode: int32 episodes finished so far.
      call: int32 model calls made in the current episode.
      total_calls: int32 model calls made since `init_loop`.
      task: the environment's `TaskSpec` (every episode of the environment is of this task).
      clock: the environment's `ClockState` (latency, async queue cursor, event steps).
    """

    env: Any
    compressor: Any
    attention: jax.Array
    chunk: jax.Array
    key: jax.Array
    episode: jax.Array
    call: jax.Array
    total_calls: jax.Array
    task: TaskSpec
    clock: ClockState


@struct.dataclass
class StepRecord:
    """What one model call did (stacked over calls by `rollout`).

    Attributes:
      num_tokens: int32 image tokens the language model saw (after FastV's cut for FastV).
      kept: ``[N]`` bool, which slots (patch positions) were kept.
      actions: ``[H, 7]`` the predicted chunk (first ``execute`` executed).
      gripper: float32 gripper aperture (m) after the executed actions.
      carrying: bool, the gripper carried a cube when the frame was taken.
      success: bool, the task was solved at some point during this call's actions.
      done: bool, the episode ended with this call (the next call starts a fresh one).
      episode: int32 index of the episode this call belongs to.
      reinits: int32 re-initializations (eq. (4)) of the compressor so far in this episode, for a
        compressor whose state counts them (DepthCache's ``reinit_count``); 0 for the others.
      delay: int32 control steps ``d`` the world ran while this call's model thought (0: ``"off"``).
      sim_step: int32 the sim's step counter after this call (control steps since the reset).
      push_step, grasp_step, success_step: int32 the episode's event steps so far (`ClockState`).
      diagnostics: the compressor's `diagnostics.CallDiagnostics` for this call (stage by stage;
        None where the caller gave no `Reduced` to `advance`).
      smooth: the episode's `smoothness.Smoothness` after this call (None: not recorded).
    """

    num_tokens: jax.Array
    kept: jax.Array
    actions: jax.Array
    gripper: jax.Array
    carrying: jax.Array
    success: jax.Array
    done: jax.Array
    episode: jax.Array
    reinits: jax.Array
    delay: jax.Array
    sim_step: jax.Array
    push_step: jax.Array
    grasp_step: jax.Array
    success_step: jax.Array
    diagnostics: Any = None
    smooth: Any = None


def _reinit_count(compressor_state) -> jax.Array:
    """The compressor state's re-initialization counter, or 0 where it keeps none."""
    count = getattr(compressor_state, "reinit_count", None)
    return jnp.zeros((), jnp.int32) if count is None else jnp.asarray(count, jnp.int32)


def _fresh(
    cfg: LoopConfig, key: jax.Array, episode, total_calls, task: TaskSpec, lat: latency.Latency
) -> LoopState:
    episode_key = jax.random.fold_in(key, episode)
    env = sim.tasks.reset_state(
        cfg.task.scene, episode_key, task.plan_obj, task.plan_dest, task.perturb
    )
    return LoopState(
        env=env,
        compressor=cfg.compressor.init(),
        attention=jnp.zeros((cfg.num_tokens,), jnp.float32),
        chunk=jnp.zeros((cfg.model.action_horizon, SIM_ACTION_DIM), jnp.float32),
        key=key,
        episode=jnp.asarray(episode, jnp.int32),
        call=jnp.zeros((), jnp.int32),
        total_calls=jnp.asarray(total_calls, jnp.int32),
        task=task,
        clock=init_clock(cfg, lat),
    )


def init_loop(
    cfg: LoopConfig,
    key: jax.Array,
    task: TaskSpec | None = None,
    lat: latency.Latency | None = None,
) -> LoopState:
    """The loop's state before the first call: episode 0 of the environment seeded by ``key``,
    of ``task`` (default ``task_spec(cfg)``, the loop's own task), each call costing ``lat``
    (default `latency.zero`; only read when ``cfg.latency_mode`` is not ``"off"``).
    """
    check_latency(cfg, lat)
    task = task_spec(cfg) if task is None else task
    return _fresh(cfg, key, 0, 0, task, latency.zero() if lat is None else lat)


def check_latency(cfg: LoopConfig, lat) -> None:
    """Raises ValueError (at trace time) for a latency the loop of ``cfg`` would ignore."""
    if lat is not None and cfg.latency_mode == "off":
        raise ValueError(
            "rollout: a latency was given but LoopConfig.latency_mode is 'off' (the world waits "
            "for the model); use latency_mode='sync', 'async' or 'rtc'"
        )


def observe_frame(cfg: LoopConfig, params, loop: LoopState) -> tuple[Frame, Any]:
    """Render, encode and build the compressor's `Frame`; returns ``(frame, observation)``."""
    obs = cfg.task.observe(loop.env)
    images = {
        CAMERA_MAP[camera]: rgb[None] for camera, rgb in zip(sim.CAMERAS, obs.rgb, strict=True)
    }
    tokens = models.encode_images(cfg.model, params, images)
    views = cfg.compressor.views
    depth = tuple(
        obs.depth[index] if view.depth_shape is not None else None
        for index, view in enumerate(views)
    )
    primary = next(i for i, view in enumerate(views) if view.role == PRIMARY)
    frame = make_frame(
        tuple(t[0] for t in tokens),
        depth,
        loop.attention,
        loop.chunk,
        obs.carrying,
        obs.robot[primary],  # robot self-filtering from the renderer's geom ids
    )
    return frame, obs


def call_spec(cfg: LoopConfig) -> CallSpec:
    """The loop's static model-call parts (`model_call.CallSpec`)."""
    prune = cfg.compressor.config if cfg.compressor.kind == MODEL else None
    return CallSpec(cfg.model, cfg.num_tokens, prune, cfg.positions, cfg.proportional_attention)


def act(
    cfg: LoopConfig, params, text, tokens, mask, positions, sizes, key, guidance=None
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The model call on ``C`` image tokens (any static C: N masked, or a compacted bucket).

    ``guidance``: an `models.RTCGuidance` for one chunk (``prev_chunk [H, A]``, `rtc_guidance`)
    to sample with Real-Time Chunking, or None (default) for plain sampling.

    Returns:
      ``(chunk [H, 7], attention_slots [N], kept_slots [N], num_tokens)``: the first 7 action
      dims; the model's attention mapped back to the N slots by position; the slots the model kept
      (the valid ones, or FastV's survivors); the image tokens the model's later layers saw.
      `model_call.call_model` is the call; this keeps the sim's action dims.
    """
    actions, attention, kept, used = call_model(
        call_spec(cfg), params, text, tokens, mask, positions, sizes, key, guidance
    )
    return actions[:, :SIM_ACTION_DIM], attention, kept, used


def model_tokens(cfg: LoopConfig, mask) -> jax.Array:
    """int32 the image tokens the model's later layers will see on the compressor's ``mask``,
    known before the call: the valid ones, or at most FastV's ``keep`` of them (FastV keeps the
    top ``keep`` valid tokens). `act` returns the same count after the call."""
    valid = jnp.sum(mask).astype(jnp.int32)
    if cfg.compressor.kind != MODEL:
        return valid
    return jnp.minimum(valid, call_spec(cfg).model_prune(mask.shape[0]).keep)


def call_delay(cfg: LoopConfig, clock: ClockState, count) -> jax.Array:
    """int32 ``d``, the control steps of a call's wait: ``clock.latency`` on ``count`` image
    tokens at the sim's control rate (`latency.delay_steps`), clipped to ``[0, MAX_DELAY]``."""
    delay = latency.delay_steps(clock.latency, count, cfg.task.control_dt)
    return jnp.clip(jnp.asarray(delay, jnp.int32), 0, latency.MAX_DELAY)


def rtc_guidance(cfg: LoopConfig, previous, cursor, delay) -> models.RTCGuidance:
    """What the ``"rtc"`` loop inpaints a call's chunk onto (`models.RTCGuidance`, one chunk).

    Args:
      cfg: the static `LoopConfig` (its model's ``H`` and ``action_dim``, ``rtc_schedule``,
        ``rtc_max_guidance_weight``).
      previous: ``[H, 7]`` the last call's chunk.
      cursor: int32 the index in ``previous`` of the next action the robot would execute (the
        `ClockState` cursor; ``H`` at an episode start: nothing queued).
      delay: int32 ``d``, this call's wait in control steps.

    Returns:
      The guidance with ``prev_chunk [H, A]``: Y, whose position ``i`` is ``previous[cursor + i]``
      (the action executed ``i`` steps after the observation), zeros past the previous chunk's
      end and in the model's padding dims ``7 .. A − 1`` (what the policy is trained on there:
      the sim's actions are padded with zeros, ``train_policy``); ``delay = d``; and
      ``execution_horizon = cursor``, so the mask's overlap ends where the previous chunk does
      (``H − cursor``). After an ``"rtc"`` call the cursor is ``max(execute, d')`` (``d'`` the
      previous call's wait): RTC's ``s = execute`` while ``d' <= execute``. At an episode start
      the cursor is ``H`` and the mask is zero: plain sampling, bit for bit.
    """
    horizon = cfg.model.action_horizon
    cursor = jnp.clip(jnp.asarray(cursor, jnp.int32), 0, horizon)
    index = cursor + jnp.arange(horizon, dtype=jnp.int32)
    ahead = previous.astype(jnp.float32)[jnp.minimum(index, horizon - 1)]
    target = jnp.where((index < horizon)[:, None], ahead, 0.0)
    target = jnp.pad(target, ((0, 0), (0, cfg.model.action_dim - SIM_ACTION_DIM)))
    return models.RTCGuidance(
        prev_chunk=target,
        delay=jnp.asarray(delay, jnp.int32),
        execution_horizon=cursor,
        max_guidance_weight=jnp.asarray(cfg.rtc_max_guidance_weight, jnp.float32),
        schedule=cfg.rtc_schedule,
    )


def _hold() -> jax.Array:
    """``[7]`` the hold action: all NaN, the controller's "no change" (set points and gripper
    command stay; `sim.controller.sanitize_action`)."""
    return jnp.full((SIM_ACTION_DIM,), jnp.nan, jnp.float32)


def _track(cfg: LoopConfig, before, env, clock: ClockState) -> ClockState:
    """``clock`` with the event steps of the control step ``before → env``."""
    fired = env.pushed & ~before.pushed
    push = jnp.where((clock.push_step < 0) & fired, env.step, clock.push_step)
    held = sim.tasks.grasped(cfg.task.scene, env.data)[env.push_obj]
    grasp = jnp.where((clock.grasp_step < 0) & (push >= 0) & held, env.step, clock.grasp_step)
    solved = cfg.task.success(env)
    success = jnp.where((clock.success_step < 0) & solved, env.step, clock.success_step)
    return clock.replace(push_step=push, grasp_step=grasp, success_step=success)


def _control(cfg: LoopConfig, env, clock: ClockState, action, boundary=False):
    """One control step: ``(env, solved after it, clock with its events)``; ``boundary``: the
    step executes the first action of a call's new chunk (`smoothness.update`)."""
    nxt = cfg.task.step(env, action)
    clock = _track(cfg, env, nxt, clock)
    smooth = smoothness.update(clock.smooth, action, boundary, cfg.task.control_dt)
    return nxt, cfg.task.success(nxt), clock.replace(smooth=smooth)


def execute_chunk(cfg: LoopConfig, env, chunk, clock: ClockState | None = None):
    """Executes the first ``cfg.execute`` actions of ``chunk``: ``(env, solved at any point)``,
    and the ``clock`` with the steps' events when one is given (``(env, solved, clock)``)."""
    track = clock is not None
    clock = init_clock(cfg) if clock is None else clock

    def one(carry, step):
        state, events = carry
        action, first = step
        state, solved, events = _control(cfg, state, events, action, first)
        return (state, events), solved

    first = jnp.arange(cfg.execute) == 0  # the chunk's first action: a boundary
    (env, clock), solved = jax.lax.scan(one, (env, clock), (chunk[: cfg.execute], first))
    return (env, solved.any(), clock) if track else (env, solved.any())


def wait_actions(cfg: LoopConfig, previous, cursor) -> tuple[jax.Array, jax.Array]:
    """What the robot does while a call's model thinks, as a function of the wait's step ``i``.

    Returns ``(actions [H + 1, 7], start)``: wait step ``i`` applies ``actions[min(start + i, H)]``:
    in ``"async"`` and ``"rtc"`` the previous chunk from ``cursor`` on, then holds (row ``H`` is
    the hold action); in ``"sync"`` ``start = H``, hold throughout.
    """
    queue = jnp.concatenate([previous.astype(jnp.float32), _hold()[None]])
    queued = cfg.latency_mode in ("async", "rtc")
    start = cursor if queued else cfg.model.action_horizon
    return queue, jnp.asarray(start, jnp.int32)


def fresh_actions(cfg: LoopConfig, chunk, delay) -> jax.Array:
    """``[execute, 7]`` the new chunk's actions the robot executes after the wait: ``chunk[j]``
    in ``"sync"``, ``chunk[delay + j]`` in ``"async"`` (the hold action past the chunk's end).

    In ``"rtc"`` this is ``chunk[j]`` as in ``"sync"``, of which `execute_call` executes
    ``j >= delay`` only (the first ``d`` positions were inpainted onto the actions of the wait),
    and all of them at an episode start.
    """
    if cfg.latency_mode != "async":
        return chunk[: cfg.execute]
    horizon = cfg.model.action_horizon
    index = delay + jnp.arange(cfg.execute)
    picked = chunk[jnp.clip(index, 0, horizon - 1)]
    return jnp.where((index < horizon)[:, None], picked, _hold()[None])


def _control_loop(cfg: LoopConfig, env, clock: ClockState, first, stop, action_at, boundary=-1):
    """Control steps ``i = first .. stop − 1`` applying ``action_at(i)``:
    ``(env, solved at any of them, clock)``; step ``boundary`` (none: -1) starts a new chunk.

    A while loop, not a scan over a fixed capacity: a call pays only for its own steps (under
    vmap, for the batch's largest), and ``first >= stop`` leaves the state untouched bit for bit.
    """

    def running(carry):
        return carry[0] < stop

    def one(carry):
        step, state, solved, events = carry
        state, now, events = _control(cfg, state, events, action_at(step), step == boundary)
        return step + 1, state, solved | now, events

    start = (jnp.asarray(first, jnp.int32), env, jnp.zeros((), bool), clock)
    _, env, solved, clock = jax.lax.while_loop(running, one, start)
    return env, solved, clock


def execute_call(
    cfg: LoopConfig, env, clock: ClockState, previous, chunk, count, delay=None
) -> tuple[Any, jax.Array, ClockState, jax.Array]:
    """The world's control steps for one model call: the wait, then the call's own actions.

    Args:
      cfg: the static `LoopConfig` (its ``latency_mode``).
      env: the `sim.EnvState` at the call's observation.
      clock: the environment's `ClockState`.
      previous: ``[H, 7]`` the last call's chunk (``"async"`` and ``"rtc"`` execute it while
        waiting).
      chunk: ``[H, 7]`` this call's chunk.
      count: int32 image tokens the language model saw (a `latency.linear` latency reads it).
      delay: int32 control steps of this call's wait; default from ``clock.latency`` and
        ``count`` (`call_delay`). ``"off"`` ignores it and waits 0 steps.

    Returns:
      ``(env, solved at any step of the call, clock, delay)``: the world ``delay + execute``
      control steps later (``execute`` in ``"off"``). In ``"rtc"``, ``max(execute, delay)`` steps
      later, ``delay + execute`` at an episode start (nothing queued: it holds, then executes
      ``chunk[0:execute]``), and the cursor is then where the robot stands in ``chunk``.
    """
    if cfg.latency_mode == "off":
        env, solved, clock = execute_chunk(cfg, env, chunk, clock)
        cursor = jnp.asarray(cfg.execute, jnp.int32)
        return env, solved, clock.replace(cursor=cursor), jnp.zeros((), jnp.int32)
    if delay is None:
        delay = call_delay(cfg, clock, count)
    delay = jnp.clip(jnp.asarray(delay, jnp.int32), 0, latency.MAX_DELAY)
    horizon = cfg.model.action_horizon
    queued = clock.cursor < horizon
    queue, start = wait_actions(cfg, previous, clock.cursor)
    wait = lambda step: queue[jnp.minimum(start + step, horizon)]  # noqa: E731
    env, waited, clock = _control_loop(cfg, env, clock, 0, delay, wait)
    if cfg.latency_mode == "rtc":
        # The new chunk from index d (its first d positions are the wait's actions), or from 0
        # when nothing was queued and the robot held; the next call observes at index
        # max(execute, offset), where the robot then stands.
        offset = jnp.where(queued, delay, 0)
        fresh = fresh_actions(cfg, chunk, delay)
        env, solved, clock = _control_loop(
            cfg, env, clock, offset, cfg.execute, fresh.__getitem__, boundary=offset
        )
        cursor = jnp.minimum(jnp.maximum(offset, cfg.execute), horizon).astype(jnp.int32)
        return env, waited | solved, clock.replace(cursor=cursor), delay
    env, solved, clock = execute_chunk(cfg, env, fresh_actions(cfg, chunk, delay), clock)
    offset = delay if cfg.latency_mode == "async" else 0
    cursor = jnp.minimum(offset + cfg.execute, horizon).astype(jnp.int32)
    return env, waited | solved, clock.replace(cursor=cursor), delay


def advance(
    cfg: LoopConfig,
    loop: LoopState,
    compressor_state,
    chunk,
    attention,
    env,
    success,
    kept,
    count,
    carrying,
    clock: ClockState | None = None,
    delay=None,
    reduced=None,
) -> tuple[LoopState, StepRecord]:
    """Book-keeping after a call: the record and the auto-reset ``where(done, fresh, current)``.

    ``clock`` and ``delay`` are `execute_call`'s (default: the loop's clock, no delay);
    ``reduced``, the compressor's output, adds the call's `diagnostics.CallDiagnostics`. The
    episode ends on success, after ``episode_calls`` calls or, with a latency, once the sim ran
    ``episode_calls · execute`` control steps (`TaskSpec`).
    """
    clock = loop.clock if clock is None else clock
    delay = jnp.zeros((), jnp.int32) if delay is None else jnp.asarray(delay, jnp.int32)
    call = loop.call + 1
    done = success | (call >= loop.task.episode_calls)
    if cfg.latency_mode != "off":  # the frozen loop's budget in simulated time
        done = done | (env.step >= loop.task.episode_calls * cfg.execute)
    total = loop.total_calls + 1
    current = loop.replace(
        env=env,
        compressor=compressor_state,
        attention=attention,
        chunk=chunk,
        call=call,
        total_calls=total,
        clock=clock,
    )
    fresh = _fresh(cfg, loop.key, loop.episode + 1, total, loop.task, clock.latency)
    record = StepRecord(
        num_tokens=count,
        kept=kept,
        actions=chunk,
        gripper=sim.tasks.aperture(env.data).astype(jnp.float32),
        carrying=jnp.asarray(carrying, bool),
        success=success,
        done=done,
        episode=loop.episode,
        reinits=_reinit_count(compressor_state),
        delay=delay,
        sim_step=env.step,
        push_step=clock.push_step,
        grasp_step=clock.grasp_step,
        success_step=clock.success_step,
        diagnostics=None
        if reduced is None
        else diagnose(cfg.compressor.config, loop.compressor, compressor_state, reduced),
        smooth=clock.smooth,
    )
    nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, current)
    return nxt, record


def sampling_key(loop: LoopState) -> jax.Array:
    """The model call's noise key: ``fold_in(fold_in(loop.key, 2**20), total_calls)`` (the
    closed loop and the deployment loop draw the same noise on the same call)."""
    return jax.random.fold_in(jax.random.fold_in(loop.key, 1 << 20), loop.total_calls)


def loop_step(cfg: LoopConfig, params, text, loop: LoopState) -> tuple[LoopState, StepRecord]:
    """One model call of the closed loop (the body of `rollout`'s scan)."""
    frame, obs = observe_frame(cfg, params, loop)
    reduced, compressor_state = cfg.compressor.step(loop.compressor, frame)
    key = sampling_key(loop)
    delay, guidance = None, None
    if cfg.latency_mode == "rtc":  # d is needed before the call: the guidance freezes d actions
        delay = call_delay(cfg, loop.clock, model_tokens(cfg, reduced.mask))
        guidance = rtc_guidance(cfg, loop.chunk, loop.clock.cursor, delay)
    chunk, attention, kept, count = act(
        cfg,
        params,
        prompt_text(cfg.model, text, loop.env),
        reduced.tokens,
        reduced.mask,
        reduced.positions,
        reduced.sizes,
        key,
        guidance,
    )
    env, success, clock, delay = execute_call(
        cfg, loop.env, loop.clock, loop.chunk, chunk, count, delay
    )
    return advance(
        cfg,
        loop,
        compressor_state,
        chunk,
        attention,
        env,
        success,
        kept,
        count,
        obs.carrying,
        clock,
        delay,
        reduced,
    )


def rollout(
    cfg: LoopConfig,
    params,
    text,
    key: jax.Array,
    task: TaskSpec | None = None,
    lat: latency.Latency | None = None,
) -> tuple[LoopState, StepRecord]:
    """``cfg.num_calls`` model calls of the closed loop inside one ``lax.scan``.

    Args:
      cfg: the static `LoopConfig`.
      params: the model params.
      text: ``(text_tokens [L], text_mask [L])`` from `instruction_tokens`.
      key: the environment's PRNG key (``vmap`` over keys for many environments).
      task: the environment's `TaskSpec` (default the loop's own task). ``vmap`` over specs and
        their instructions (``text``) runs several tasks in one compile; give ``cfg`` the
        ``num_calls`` of the longest.
      lat: the environment's `latency.Latency` (default `latency.zero`), for a ``cfg`` whose
        ``latency_mode`` is not ``"off"``. It is data: ``vmap`` over it, or call the
        jitted rollout with another value, and the compile is reused.

    Returns:
      ``(final LoopState, records)``: a `StepRecord` with a leading ``[num_calls]`` axis.
    """
    return jax.lax.scan(
        lambda loop, _: loop_step(cfg, params, text, loop),
        init_loop(cfg, key, task, lat),
        None,
        length=cfg.num_calls,
    )


def episode_success(records: StepRecord) -> np.ndarray:
    """Per finished-or-running episode (in order), whether it succeeded (host side, one env)."""
    episodes = np.asarray(records.episode)
    success = np.asarray(records.success)
    return np.array([bool(success[episodes == e].any()) for e in np.unique(episodes)])


def episode_stats(records: StepRecord, control_dt: float) -> dict[str, np.ndarray]:
    """Per finished-or-running episode (in order, host side, one environment), in simulated time.

    Args:
      records: one environment's stacked `StepRecord` (``[num_calls]`` leaves).
      control_dt: seconds per control step (`sim.Task.control_dt`).

    Returns:
      A dict of ``[episodes]`` arrays: ``success`` (bool), ``done`` (the episode ended within the
      records), ``calls``, ``sim_s`` (simulated seconds the episode ran), ``completion_s``
      (seconds to the first success; NaN if none), ``push_s`` (seconds at the push; NaN if none),
      ``recovery_s`` (seconds from the push to the first grasp of the pushed cube after it; NaN
      without a push or a grasp), ``mean_delay`` (control steps waited per call), and the
      jerk of the executed commands (`smoothness`; NaN where the records carry none):
      ``mean_jerk`` over every step and ``boundary_jerk`` at the chunk boundaries (m/s³).
    """
    rec = jax.tree.map(np.asarray, records)
    rows = {k: [] for k in ("success", "done", "calls", "sim_s", "completion_s", "push_s")}
    rows |= {"recovery_s": [], "mean_delay": [], "mean_jerk": [], "boundary_jerk": []}

    def seconds(step):
        return float(step) * control_dt if step >= 0 else float("nan")

    for episode in np.unique(rec.episode):
        where = np.nonzero(rec.episode == episode)[0]
        last = where[-1]
        push, grasp = int(rec.push_step[last]), int(rec.grasp_step[last])
        rows["success"].append(bool(rec.success[where].any()))
        rows["done"].append(bool(rec.done[last]))
        rows["calls"].append(int(where.size))
        rows["sim_s"].append(seconds(int(rec.sim_step[last])))
        rows["completion_s"].append(seconds(int(rec.success_step[last])))
        rows["push_s"].append(seconds(push))
        rows["recovery_s"].append(seconds(grasp - push) if push >= 0 and grasp >= 0 else np.nan)
        rows["mean_delay"].append(float(rec.delay[where].mean()))
        smooth = None if rec.smooth is None else jax.tree.map(lambda x, i=last: x[i], rec.smooth)
        rows["mean_jerk"].append(np.nan if smooth is None else float(smoothness.mean_jerk(smooth)))
        rows["boundary_jerk"].append(
            np.nan if smooth is None else float(smoothness.boundary_jerk(smooth))
        )
    return {k: np.asarray(v) for k, v in rows.items()}
