"""A synthetic moving tabletop scene, in pure JAX: `Frame`s for demos, tests and benchmarks.

No simulator and no model: every view's depth map is drawn analytically and its tokens are derived
from per-patch surface features plus noise, so patches of the same surface get similar tokens (and
merge), and a moving object really changes the tokens and the depth where it passes. It exercises
every branch of DepthCache on any `DepthCacheConfig` layout:

* primary view: a far wall, a table plane sloping towards the camera, two distractor boxes and a
  target box; an "arm" box sweeps across the upper half during ``arm_steps`` (→ eq. (3) restore);
  the target is carried (``carrying`` true) between the grasp and the release and is put down
  somewhere else (→ eq. (4) re-initialization once the gripper is free), and can be displaced once
  more at ``displace_step``;
* wrist views: a near table whose texture slides while the hand moves, the target between the
  fingers while grasping and carrying;
* attention (the *previous* call's, so frame t carries frame t−1's, zeros at t = 0) concentrates on
  the target box;
* action chunks follow transit → grasp (slow, gripper closes) → transport → release (slow, gripper
  opens) → transit, which drives the wrist two-state machine Merge → Full-View → Merge → ...;
* optional sensor holes: whole patches (fixed per episode, like a reflective surface) and scattered
  pixels (per step), read as 0 or NaN.

Everything is deterministic given the key, and ``t`` may be traced (``vmap`` over time builds an
episode in one call).

Example:
  >>> cfg = DepthCacheConfig()
  >>> frames = make_episode(cfg, jax.random.key(0), 60)     # Frame with a leading [60] axis
  >>> frame = synthetic_frame(cfg, jax.random.key(0), 7)    # one step
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from depthcache_jax.config import PRIMARY, DepthCacheConfig, ViewSpec
from depthcache_jax.depth import to_patches
from depthcache_jax.types import Frame

# Surface labels (token features are their one-hot plus depth).
WALL, TABLE, BOX_A, BOX_B, TARGET, ARM = range(6)
NUM_LABELS = 6
LABEL_NAMES = ("wall", "table", "box_a", "box_b", "target", "arm")
# RGB colour of each surface (for `synthetic_images` and the token-map figures).
PALETTE = np.array(
    [[200, 200, 210], [150, 110, 70], [60, 120, 200], [80, 170, 90], [220, 60, 50], [90, 90, 90]],
    np.uint8,
)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Timeline and geometry of the synthetic episode (static, hashable).

    Image coordinates are fractions of the view: ``u`` left→right, ``v`` top→bottom. Steps are
    control steps (one `Frame` each).

    Attributes:
      wall_depth: depth of the background wall (m), above ``horizon``.
      table_far / table_near: table depth at the horizon / at the bottom edge (m).
      horizon: ``v`` where the wall meets the table.
      boxes: distractor boxes ``(u0, u1, v0, v1, height)``; height is how far the box face stands
        in front of the table (m).
      target: the target box ``(u0, u1, v0, v1, height)`` at the start.
      arm_steps: ``(start, end)`` steps during which the arm sweeps left→right; ``None`` for never.
      arm_box: ``(v0, v1, width, depth)`` of the arm (it spans ``v0..v1``; depth in m).
      grasp_step / release_step: the gripper closes / opens at these steps; ``carrying`` holds in
        between. The target moves by ``carry_shift`` (u, v) while carried.
      slow_before / slow_after: steps of slow motion around a grasp or release.
      displace_step: the target jumps by ``displace_shift`` at this step (someone bumps it);
        ``None`` for never.
      action_horizon: H_a of the synthetic action chunks.
      transit_speed / slow_speed: end-effector translation per action step in transit / near a
        grasp (action units; DepthCache's defaults switch at 0.3 / 0.15).
      depth_noise: per-pixel Gaussian depth noise (m).
      token_noise: per-step token noise relative to the feature scale.
      texture: fixed per-patch token texture (breaks ties between identical patches).
      hole_patches: probability that a patch is a sensor hole for the whole episode.
      hole_pixels: probability that a pixel drops out in a step.
      hole_mode: what a hole reads: ``"zero"`` (RealSense) or ``"nan"``.
      wrist_depth: give auxiliary views with a ``depth_shape`` a depth map (else ``None``).
    """

    wall_depth: float = 2.5
    table_far: float = 1.6
    table_near: float = 0.7
    horizon: float = 0.35
    boxes: tuple[tuple[float, float, float, float, float], ...] = (
        (0.10, 0.28, 0.45, 0.62, 0.10),
        (0.72, 0.92, 0.70, 0.88, 0.12),
    )
    target: tuple[float, float, float, float, float] = (0.44, 0.58, 0.55, 0.70, 0.08)
    arm_steps: tuple[int, int] | None = (12, 22)
    arm_box: tuple[float, float, float, float] = (0.0, 0.42, 0.30, 1.0)
    grasp_step: int = 30
    release_step: int = 42
    carry_shift: tuple[float, float] = (0.22, 0.10)
    slow_before: int = 5
    slow_after: int = 3
    displace_step: int | None = 54
    displace_shift: tuple[float, float] = (-0.30, 0.0)
    action_horizon: int = 8
    transit_speed: float = 0.6
    slow_speed: float = 0.05
    depth_noise: float = 0.002
    token_noise: float = 0.05
    texture: float = 0.02
    hole_patches: float = 0.0
    hole_pixels: float = 0.0
    hole_mode: Literal["zero", "nan"] = "zero"
    wrist_depth: bool = True

    def __post_init__(self):
        if self.hole_mode not in ("zero", "nan"):
            raise ValueError(f"SceneConfig.hole_mode: 'zero' or 'nan', got {self.hole_mode!r}")
        if not self.grasp_step < self.release_step:
            raise ValueError(
                f"SceneConfig: grasp_step={self.grasp_step} must precede "
                f"release_step={self.release_step}"
            )
        if self.action_horizon < 1:
            raise ValueError(f"SceneConfig.action_horizon must be >= 1, got {self.action_horizon}")


def image_shape(view: ViewSpec) -> tuple[int, int]:
    """Pixel resolution of a view's synthetic images: its depth shape, else 8 px per patch."""
    if view.depth_shape is not None:
        return view.depth_shape
    return view.grid[0] * 8, view.grid[1] * 8


def _coords(shape):
    height, width = shape
    v = (jnp.arange(height, dtype=jnp.float32) + 0.5) / height
    u = (jnp.arange(width, dtype=jnp.float32) + 0.5) / width
    return jnp.meshgrid(v, u, indexing="ij")


def _inside(v, u, u0, u1, v0, v1):
    return (u >= u0) & (u < u1) & (v >= v0) & (v < v1)


def carrying_at(scene: SceneConfig, t) -> jax.Array:
    """Whether the gripper holds the target at step ``t`` (grasp ≤ t < release)."""
    t = jnp.asarray(t)
    return (t >= scene.grasp_step) & (t < scene.release_step)


def target_offset(scene: SceneConfig, t) -> tuple[jax.Array, jax.Array]:
    """``(du, dv)`` of the target at step ``t``: carried between grasp and release, then bumped."""
    t = jnp.asarray(t, jnp.float32)
    carried = jnp.clip(
        (t - scene.grasp_step) / max(scene.release_step - scene.grasp_step, 1), 0.0, 1.0
    )
    du = carried * scene.carry_shift[0]
    dv = carried * scene.carry_shift[1]
    if scene.displace_step is not None:
        bumped = t >= scene.displace_step
        du = du + jnp.where(bumped, scene.displace_shift[0], 0.0)
        dv = dv + jnp.where(bumped, scene.displace_shift[1], 0.0)
    return du, dv


def primary_scene(scene: SceneConfig, shape: tuple[int, int], t) -> tuple[jax.Array, jax.Array]:
    """Noise-free ``(depth [H, W] metres, label [H, W] int32)`` of the third-person view at ``t``."""
    v, u = _coords(shape)
    slope = (v - scene.horizon) / (1.0 - scene.horizon)
    table = scene.table_far + (scene.table_near - scene.table_far) * slope
    on_wall = v < scene.horizon
    depth = jnp.where(on_wall, scene.wall_depth, table)
    label = jnp.where(on_wall, WALL, TABLE).astype(jnp.int32)

    def table_at(v_bottom):
        return scene.table_far + (scene.table_near - scene.table_far) * (
            (v_bottom - scene.horizon) / (1.0 - scene.horizon)
        )

    for index, (u0, u1, v0, v1, height) in enumerate(scene.boxes):
        inside = _inside(v, u, u0, u1, v0, v1)
        depth = jnp.where(inside, table_at(v1) - height, depth)
        label = jnp.where(inside, BOX_A + index % 2, label)

    du, dv = target_offset(scene, t)
    u0, u1, v0, v1, height = scene.target
    inside = _inside(v, u, u0 + du, u1 + du, v0 + dv, v1 + dv)
    # Lifted while carried: a little nearer the camera.
    lift = jnp.where(carrying_at(scene, t), 0.05, 0.0)
    depth = jnp.where(inside, table_at(v1 + dv) - height - lift, depth)
    label = jnp.where(inside, TARGET, label)

    if scene.arm_steps is not None:
        start, end = scene.arm_steps
        t_float = jnp.asarray(t, jnp.float32)
        progress = (t_float - start) / max(end - start, 1)
        av0, av1, width, arm_depth = scene.arm_box
        centre = -width + (1.0 + 2.0 * width) * progress
        active = (t_float >= start) & (t_float <= end)
        inside = active & _inside(v, u, centre - width / 2, centre + width / 2, av0, av1)
        depth = jnp.where(inside, arm_depth, depth)
        label = jnp.where(inside, ARM, label)
    return depth.astype(jnp.float32), label


def wrist_scene(scene: SceneConfig, shape: tuple[int, int], t) -> tuple[jax.Array, jax.Array]:
    """Noise-free ``(depth, label)`` of a wrist view: a near table sliding with the hand's motion."""
    v, u = _coords(shape)
    t_float = jnp.asarray(t, jnp.float32)
    # The view slides with the accumulated hand motion; stripes of the table texture show it.
    shift = 0.07 * t_float
    stripe = jnp.sin(2 * jnp.pi * (u + shift) * 3.0) > 0.3
    depth = 0.30 + 0.05 * v
    label = jnp.where(stripe, BOX_B, TABLE).astype(jnp.int32)
    near = (t_float >= scene.grasp_step - scene.slow_before) & (
        t_float < scene.release_step + scene.slow_after
    )
    held = near & _inside(v, u, 0.35, 0.65, 0.35, 0.75)
    depth = jnp.where(held, 0.12, depth)
    label = jnp.where(held, TARGET, label)
    fingers = _inside(v, u, 0.15, 0.3, 0.8, 1.0) | _inside(v, u, 0.7, 0.85, 0.8, 1.0)
    depth = jnp.where(fingers, 0.05, depth)
    label = jnp.where(fingers, ARM, label)
    return depth.astype(jnp.float32), label


def _view_scene(scene, view, t):
    if view.role == PRIMARY:
        return primary_scene(scene, image_shape(view), t)
    return wrist_scene(scene, image_shape(view), t)


def _patch_features(view: ViewSpec, depth, label):
    """``[P, NUM_LABELS + 1]``: each patch's label histogram and its mean depth (scaled)."""
    onehot = jax.nn.one_hot(label, NUM_LABELS, dtype=jnp.float32)
    hist = jnp.stack(
        [to_patches(onehot[..., k], view.grid).mean(axis=1) for k in range(NUM_LABELS)], axis=1
    )
    mean_depth = to_patches(depth, view.grid).mean(axis=1, keepdims=True)
    return jnp.concatenate([hist, mean_depth / 2.0], axis=1)


def _apply_holes(scene: SceneConfig, view: ViewSpec, depth, key, t):
    if scene.hole_patches <= 0 and scene.hole_pixels <= 0:
        return depth
    rows, cols = view.grid
    patch_h, patch_w = view.patch_pixels
    hole = jnp.zeros(depth.shape, bool)
    if scene.hole_patches > 0:
        per_patch = jax.random.bernoulli(jax.random.fold_in(key, 1), scene.hole_patches, view.grid)
        hole = hole | jnp.repeat(jnp.repeat(per_patch, patch_h, 0), patch_w, 1)
    if scene.hole_pixels > 0:
        step_key = jax.random.fold_in(jax.random.fold_in(key, 2), t)
        hole = hole | jax.random.bernoulli(step_key, scene.hole_pixels, depth.shape)
    value = 0.0 if scene.hole_mode == "zero" else jnp.nan
    del rows, cols
    return jnp.where(hole, value, depth)


def _attention(scene: SceneConfig, cfg: DepthCacheConfig, t, key) -> jax.Array:
    """``[N]`` text→image attention of the model call at ``t``: mostly on the target box."""
    parts = []
    for view in cfg.views:
        _, label = _view_scene(scene, view, t)
        target = jax.nn.one_hot(label, NUM_LABELS)[..., TARGET]
        share = to_patches(target, view.grid).mean(axis=1)
        weight = 0.05 + 4.0 * share if view.role == PRIMARY else 0.05 + 1.0 * share
        parts.append(weight)
    attention = jnp.concatenate(parts)
    jitter = jax.random.uniform(key, attention.shape, minval=0.8, maxval=1.2)
    attention = attention * jitter
    return (attention / attention.sum()).astype(jnp.float32)


def action_at(scene: SceneConfig, t, action_dim: int = 7, translation=(0, 1, 2), gripper=6):
    """One action ``[action_dim]`` at step ``t``: translation speed by phase, gripper ∓1."""
    t = jnp.asarray(t)
    slow = jnp.zeros((), bool)
    for event in (scene.grasp_step, scene.release_step):
        slow = slow | ((t >= event - scene.slow_before) & (t < event + scene.slow_after))
    speed = jnp.where(slow, scene.slow_speed, scene.transit_speed)
    angle = 0.3 * jnp.asarray(t, jnp.float32)
    direction = jnp.stack([jnp.cos(angle), jnp.sin(angle), 0.3 * jnp.ones_like(angle)])
    direction = direction / jnp.linalg.norm(direction)
    action = jnp.zeros((action_dim,), jnp.float32)
    for dim, value in zip(translation, direction * speed, strict=False):
        action = action.at[dim].set(value)
    closed = carrying_at(scene, t)
    return action.at[gripper].set(jnp.where(closed, 1.0, -1.0))


def action_chunk(scene: SceneConfig, cfg: DepthCacheConfig, t) -> jax.Array:
    """``[H_a, A]`` the chunk predicted at ``t − 1`` for steps ``t .. t + H_a − 1`` (zeros at t=0)."""
    layout = cfg.actions
    steps = jnp.asarray(t) + jnp.arange(scene.action_horizon)
    chunk = jax.vmap(
        lambda s: action_at(scene, s, layout.action_dim, layout.translation, layout.gripper)
    )(steps)
    return jnp.where(jnp.asarray(t) > 0, chunk, 0.0)


def synthetic_frame(
    cfg: DepthCacheConfig, key: jax.Array, t, scene: SceneConfig | None = None
) -> Frame:
    """The `Frame` of step ``t`` of the episode seeded by ``key`` (``t`` may be traced).

    Args:
      cfg: the compressor layout (views, grids, token width, depth shapes, action layout).
      key: the episode's PRNG key; the token projection, textures and holes come from it.
      t: int step.
      scene: timeline and geometry (default `SceneConfig()`).

    Returns:
      A `Frame` whose tokens are ``float32 [N_v, D]`` per view.
    """
    scene = SceneConfig() if scene is None else scene
    dim = cfg.views[0].token_dim
    project_key, texture_key, noise_key, depth_key, hole_key, attn_key = jax.random.split(key, 6)
    projection = jax.random.normal(project_key, (NUM_LABELS + 1, dim), jnp.float32)
    tokens, depths = [], []
    for index, view in enumerate(cfg.views):
        depth, label = _view_scene(scene, view, t)
        features = _patch_features(view, depth, label)
        texture = jax.random.normal(
            jax.random.fold_in(texture_key, index), (view.num_patches, dim), jnp.float32
        )
        noise = jax.random.normal(
            jax.random.fold_in(jax.random.fold_in(noise_key, index), t),
            (view.num_patches, dim),
            jnp.float32,
        )
        tokens.append(features @ projection + scene.texture * texture + scene.token_noise * noise)
        wants_depth = view.depth_shape is not None and (view.role == PRIMARY or scene.wrist_depth)
        if wants_depth:
            step_key = jax.random.fold_in(jax.random.fold_in(depth_key, index), t)
            depth = depth + scene.depth_noise * jax.random.normal(step_key, depth.shape)
            depth = _apply_holes(scene, view, depth, jax.random.fold_in(hole_key, index), t)
            depths.append(depth.astype(jnp.float32))
        else:
            depths.append(None)
    previous = jnp.maximum(jnp.asarray(t) - 1, 0)
    attention = _attention(scene, cfg, previous, jax.random.fold_in(attn_key, t))
    attention = jnp.where(jnp.asarray(t) > 0, attention, 0.0)
    return Frame(
        tokens=tuple(tokens),
        depth=tuple(depths),
        attention=attention,
        actions=action_chunk(scene, cfg, t),
        carrying=carrying_at(scene, t),
    )


@functools.partial(jax.jit, static_argnums=(0, 2, 3))
def _episode(cfg, key, num_steps, scene):
    return jax.vmap(lambda t: synthetic_frame(cfg, key, t, scene))(jnp.arange(num_steps))


def make_episode(
    cfg: DepthCacheConfig, key: jax.Array, num_steps: int = 60, scene: SceneConfig | None = None
) -> Frame:
    """All ``num_steps`` frames at once: a `Frame` whose leaves have a leading ``[T]`` axis.

    Feed it to ``lax.scan(lambda s, f: step(cfg, s, f)[::-1], init(cfg), frames)``. Memory is
    ``T·N·D·4`` bytes of tokens (60 steps of the pi0.5 layout: 250 MB); for long episodes call
    `synthetic_frame` per step instead.
    """
    return _episode(cfg, key, int(num_steps), SceneConfig() if scene is None else scene)


def synthetic_images(cfg: DepthCacheConfig, t, scene: SceneConfig | None = None) -> tuple:
    """Per view an RGB ``uint8 [H, W, 3]`` image of step ``t`` (numpy; for figures), shaded by depth."""
    scene = SceneConfig() if scene is None else scene
    images = []
    for view in cfg.views:
        depth, label = (np.asarray(a) for a in _view_scene(scene, view, int(t)))
        shade = np.clip(1.15 - 0.2 * depth, 0.5, 1.0)[..., None]
        images.append((PALETTE[label] * shade).astype(np.uint8))
    return tuple(images)
