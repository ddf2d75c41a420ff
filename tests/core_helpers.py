"""Small layouts and frame builders shared by the core's tests (fast on a 2-core CPU)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from depthcache_jax import DepthCacheConfig, Frame, ViewSpec

GRID = (4, 4)
DIM = 8
DEPTH = (16, 16)


def small_config(**changes) -> DepthCacheConfig:
    """Primary 4x4 grid with 16x16 depth, wrist 4x4 without depth, tokens of width 8."""
    views = (
        ViewSpec("base_0_rgb", "primary", GRID, DIM, DEPTH),
        ViewSpec("left_wrist_0_rgb", "auxiliary", GRID, DIM, None),
    )
    return DepthCacheConfig(views=views, **changes)


def scene_depth(shift: float = 0.0, box_at: int = 0) -> np.ndarray:
    """16x16 depth: far wall (rows 0-3), table sloping 0.8→1.1 m, a 0.5 m box of 4x4 px."""
    rows = np.arange(DEPTH[0], dtype=np.float32)[:, None]
    depth = np.where(rows < 4, 3.0, 0.8 + 0.02 * (rows - 4)) * np.ones(DEPTH, np.float32)
    depth[8:12, box_at : box_at + 4] = 0.5
    return (depth + shift).astype(np.float32)


def make_frame(
    cfg: DepthCacheConfig,
    rng: np.random.Generator,
    depth: np.ndarray | None = None,
    attention: np.ndarray | None = None,
    actions: np.ndarray | None = None,
    carrying: bool = False,
) -> Frame:
    """A frame with continuous random tokens (no ties) and the given depth/attention/actions."""
    tokens = tuple(
        jnp.asarray(rng.normal(size=(v.num_patches, v.token_dim)).astype(np.float32))
        for v in cfg.views
    )
    depths = tuple(
        None
        if v.depth_shape is None
        else jnp.asarray(scene_depth() if depth is None or v.role != "primary" else depth)
        for v in cfg.views
    )
    if attention is None:
        attention = np.zeros(cfg.num_tokens, np.float32)
    if actions is None:
        actions = np.zeros((4, cfg.actions.action_dim), np.float32)
    return Frame(
        tokens=tokens,
        depth=depths,
        attention=jnp.asarray(attention, jnp.float32),
        actions=jnp.asarray(actions, jnp.float32),
        carrying=jnp.asarray(carrying),
    )


def attention_on(cfg: DepthCacheConfig, patches) -> np.ndarray:
    """Attention concentrated on the given primary patches."""
    attention = np.zeros(cfg.num_tokens, np.float32)
    attention[cfg.view_offsets[cfg.primary_index] + np.asarray(patches)] = 1.0
    return attention


def transit_chunk(cfg: DepthCacheConfig, horizon: int = 4) -> np.ndarray:
    """Large end-effector motion, gripper constant: the wrist machine's Merge condition."""
    chunk = np.zeros((horizon, cfg.actions.action_dim), np.float32)
    chunk[:, 0] = 0.8
    chunk[:, cfg.actions.gripper] = -1.0
    return chunk


def grasp_chunk(cfg: DepthCacheConfig, horizon: int = 4) -> np.ndarray:
    """Small motion while the gripper closes: the wrist machine's Full-View condition."""
    chunk = np.zeros((horizon, cfg.actions.action_dim), np.float32)
    chunk[:, cfg.actions.gripper] = np.linspace(-1.0, 1.0, horizon)
    return chunk
