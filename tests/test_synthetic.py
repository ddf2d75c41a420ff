"""The synthetic tabletop scene: deterministic, shaped for any layout, holes on request."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from depthcache_jax import DepthCacheConfig, ViewSpec, check_frame, init, step
from depthcache_jax.synthetic import (
    SceneConfig,
    action_chunk,
    carrying_at,
    make_episode,
    synthetic_frame,
    synthetic_images,
)


def tiny(depth_wrist=True) -> DepthCacheConfig:
    views = (
        ViewSpec("base_0_rgb", "primary", (4, 4), 8, (16, 16)),
        ViewSpec("left_wrist_0_rgb", "auxiliary", (4, 4), 8, (16, 16) if depth_wrist else None),
    )
    return DepthCacheConfig(views=views)


def _leaves_equal(a, b):
    return all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_deterministic_from_the_key():
    cfg = tiny()
    first = synthetic_frame(cfg, jax.random.key(3), 9)
    again = synthetic_frame(cfg, jax.random.key(3), 9)
    other = synthetic_frame(cfg, jax.random.key(4), 9)
    assert _leaves_equal(first, again)
    assert not np.allclose(first.tokens[0], other.tokens[0])


@pytest.mark.parametrize("depth_wrist", [True, False])
def test_shapes_follow_the_layout(depth_wrist):
    cfg = tiny(depth_wrist)
    frame = synthetic_frame(cfg, jax.random.key(0), 5)
    check_frame(cfg, frame)
    assert frame.tokens[0].shape == (16, 8) and frame.tokens[0].dtype == jnp.float32
    assert frame.depth[0].shape == (16, 16)
    assert (frame.depth[1] is None) == (not depth_wrist)
    assert frame.actions.shape == (SceneConfig().action_horizon, 7)
    images = synthetic_images(cfg, 5)
    assert images[0].shape == (16, 16, 3) and images[0].dtype == np.uint8
    # A view without depth gets 8 pixels per patch.
    assert images[1].shape == ((16, 16, 3) if depth_wrist else (32, 32, 3))


def test_episode_equals_per_step_frames():
    cfg = tiny()
    key = jax.random.key(1)
    episode = make_episode(cfg, key, 8)
    assert episode.tokens[0].shape == (8, 16, 8)
    frame = synthetic_frame(cfg, key, 6)
    np.testing.assert_allclose(episode.tokens[0][6], frame.tokens[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(episode.depth[0][6], frame.depth[0], rtol=1e-6)
    assert bool(episode.carrying[6]) == bool(frame.carrying)


def test_signals_of_the_timeline():
    scene = SceneConfig()
    cfg = tiny()
    # No signal at t = 0 (there was no previous model call); a distribution afterwards.
    first = synthetic_frame(cfg, jax.random.key(0), 0)
    assert float(jnp.abs(first.attention).sum()) == 0.0 and float(jnp.abs(first.actions).sum()) == 0
    later = synthetic_frame(cfg, jax.random.key(0), 3)
    np.testing.assert_allclose(float(later.attention.sum()), 1.0, rtol=1e-5)
    assert bool(carrying_at(scene, scene.grasp_step))
    assert not bool(carrying_at(scene, scene.release_step))
    # The gripper closes inside the chunk just before the grasp, and the motion is slow there.
    chunk = action_chunk(scene, cfg, scene.grasp_step - scene.slow_before)
    assert float(chunk[:, 6].max() - chunk[:, 6].min()) == 2.0
    assert float(jnp.linalg.norm(chunk[:, :3], axis=-1).mean()) < cfg.aux_motion_low


def test_arm_moves_depth_in_the_primary_view():
    cfg = tiny()
    key = jax.random.key(0)
    start, end = SceneConfig().arm_steps
    before = synthetic_frame(cfg, key, start - 1).depth[0]
    during = synthetic_frame(cfg, key, (start + end) // 2).depth[0]
    assert float(jnp.abs(during - before).max()) > 0.5


@functools.cache
def _primary_depths(cfg, scene, steps):
    """``[steps, H, W]`` primary depth of episode 0 (jitted on the depth alone: a fast compile)."""
    depth = jax.jit(lambda t: synthetic_frame(cfg, jax.random.key(0), t, scene).depth[0])
    return np.stack([np.asarray(depth(t)) for t in range(steps)])


@pytest.mark.parametrize("mode", ["zero", "nan"])
def test_sensor_holes(mode):
    """Whole-patch holes are fixed over the episode; pixel drop-outs are redrawn every step."""
    cfg = tiny()
    steps = 6
    scene = SceneConfig(hole_patches=0.3, hole_pixels=0.05, hole_mode=mode)
    depth = _primary_depths(cfg, scene, steps)
    clean = _primary_depths(cfg, SceneConfig(), steps)
    assert np.all(np.isfinite(clean) & (clean > 0))
    holes = np.isnan(depth) if mode == "nan" else depth == 0
    # A hole replaces the reading and nothing else.
    np.testing.assert_array_equal(np.where(holes, clean, depth), clean)
    # Per step, the patches that are holes in every pixel (4x4 pixels each: a pixel drop-out rate
    # of 0.05 alone fills one with probability 1.5e-21) are the same set, every step.
    per_patch = holes.reshape(steps, 4, 4, 4, 4).transpose(0, 1, 3, 2, 4).reshape(steps, 16, 16)
    whole = per_patch.all(axis=2)
    assert 0 < whole[0].sum() < 16
    for t in range(1, steps):
        np.testing.assert_array_equal(whole[t], whole[0], err_msg=f"patch holes at step {t}")
    # Outside them the pixel drop-outs change from step to step.
    scattered = per_patch[:, ~whole[0]]
    assert scattered[0].any()
    assert all((scattered[t] != scattered[0]).any() for t in range(1, steps))


def test_drives_the_compressor_through_its_cycle():
    cfg = tiny()
    frames = make_episode(cfg, jax.random.key(0), 60)

    def body(state, frame):
        reduced, state = step(cfg, state, frame)
        return state, (reduced.num_tokens, state.aux_mode)

    state, (counts, modes) = jax.lax.scan(body, init(cfg), frames)
    assert int(counts.min()) < cfg.num_tokens
    assert int(state.restore_count) >= 1
    assert int(state.reinit_count) >= 1
    assert set(np.asarray(modes).tolist()) == {0, 1}
