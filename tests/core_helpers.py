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


# ---- pi0.5's grid: a scene where most patches are free ------------------------------------------

WIDE_GRID = (16, 16)
WIDE_DEPTH = (64, 64)  # 4x4 pixels per patch


def wide_config(**changes) -> DepthCacheConfig:
    """Primary 16x16 grid (pi0.5's) with 64x64 depth, wrist 16x16 without depth, tokens of width 8."""
    views = (
        ViewSpec("base_0_rgb", "primary", WIDE_GRID, DIM, WIDE_DEPTH),
        ViewSpec("left_wrist_0_rgb", "auxiliary", WIDE_GRID, DIM, None),
    )
    return DepthCacheConfig(views=views, **changes)


def wide_scene_depth() -> np.ndarray:
    """64x64 depth of a tabletop seen from the front.

    * far wall (3 m): pixel rows 0-11 = patch rows 0-2;
    * a table in perspective, depth 62.4 / (row + 15): 2.31 m at pixel row 12, 0.8 m at row 63, at
      most 3.7% per pixel row (below τ_edge); most patches are near, few far, so K-Means moves
      well away from its quantile init (0 vs 10 Lloyd iterations give different regions);
    * a 0.5 m box on pixel rows 36-51, cols 20-35 = patch rows 9-12, cols 5-8 (4x4 patches);
    * a sensor hole (reads 0) over patches (15, 0) and (15, 1): unknown depth.

    Depth edges: the wall/table border marks patch rows 2 and 3 (32 patches); the box outline marks
    its 12 border patches and the 16 table patches around it (28): 60 edge patches, so most of the
    256 patches are free.
    """
    rows = np.arange(WIDE_DEPTH[0], dtype=np.float32)[:, None]
    table = 62.4 / (rows + 15)
    depth = np.where(rows < 12, 3.0, table) * np.ones(WIDE_DEPTH, np.float32)
    depth[36:52, 20:36] = 0.5
    depth[60:64, 0:8] = 0.0
    return depth.astype(np.float32)


def blob_attention(cfg: DepthCacheConfig, rng: np.random.Generator, center=(10, 6)) -> np.ndarray:
    """Non-one-hot attention: a Gaussian blob (σ = 2 patches) on the box plus low noise everywhere.

    μ and μ + σ protect different sets here (one-hot attention would make them equal)."""
    attention = np.zeros(cfg.num_tokens, np.float32)
    rows, cols = cfg.primary.grid
    y, x = np.mgrid[0:rows, 0:cols]
    blob = np.exp(-((y - center[0]) ** 2 + (x - center[1]) ** 2) / 8.0)
    noise = 0.05 * rng.uniform(size=rows * cols)
    start = cfg.view_offsets[cfg.primary_index]
    attention[start : start + rows * cols] = (blob.ravel() + noise).astype(np.float32)
    return attention
