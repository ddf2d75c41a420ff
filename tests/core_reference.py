"""A plain NumPy reference of the primary view's stages (Sec. III-B), for value checks of the core.

Written from `shared/reference/method.md`, not from the package: patch depth (median of the valid
pixels), depth edges (largest jump between adjacent valid pixels), P = P_att ∪ P_edge with the
μ + σ threshold, 1-D K-Means (quantile init, Lloyd), eq. (1) ratios, m_k = ⌊r_k·|R_k|⌋ and eq. (2).
"""

from __future__ import annotations

import numpy as np


def blocks(image: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """``[H, W]`` → ``[P, ph*pw]``, patches in raster order."""
    rows, cols = grid
    height, width = image.shape
    return (
        image.reshape(rows, height // rows, cols, width // cols)
        .transpose(0, 2, 1, 3)
        .reshape(rows * cols, -1)
    )


def valid_pixels(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 1e-6)


def patch_depth(depth: np.ndarray, grid, min_fraction: float = 0.25):
    """``(depth [P], known [P])``: median of each patch's valid pixels (0 where unknown)."""
    pixels, ok = blocks(depth, grid), blocks(valid_pixels(depth), grid)
    need = max(1, int(np.ceil(min_fraction * pixels.shape[1] - 1e-6)))
    out = np.zeros(len(pixels), np.float32)
    known = ok.sum(axis=1) >= need
    for patch in np.flatnonzero(known):
        out[patch] = np.median(pixels[patch][ok[patch]])
    return out, known


def edge_strength(depth: np.ndarray, grid, relative: bool = True) -> np.ndarray:
    """Per patch, the largest (relative) jump between 4-adjacent valid pixels, credited to both."""
    ok = valid_pixels(depth)
    safe = np.where(ok, depth, 1.0).astype(np.float64)
    per_pixel = np.zeros(depth.shape)
    for axis in (0, 1):
        a = safe[1:] if axis == 0 else safe[:, 1:]
        b = safe[:-1] if axis == 0 else safe[:, :-1]
        both = (ok[1:] & ok[:-1]) if axis == 0 else (ok[:, 1:] & ok[:, :-1])
        jump = np.abs(a - b) / (np.minimum(a, b) if relative else 1.0)
        jump = np.where(both, jump, 0.0)
        if axis == 0:
            per_pixel[1:] = np.maximum(per_pixel[1:], jump)
            per_pixel[:-1] = np.maximum(per_pixel[:-1], jump)
        else:
            per_pixel[:, 1:] = np.maximum(per_pixel[:, 1:], jump)
            per_pixel[:, :-1] = np.maximum(per_pixel[:, :-1], jump)
    return blocks(per_pixel, grid).max(axis=1)


def attention_protected(attention_sum: np.ndarray, num_std: float = 1.0) -> np.ndarray:
    """P_att: accumulated attention strictly above μ + num_std·σ (population σ)."""
    values = np.asarray(attention_sum, np.float64)
    return values > values.mean() + num_std * values.std()


def kmeans(values: np.ndarray, mask: np.ndarray, k: int, iters: int):
    """Lloyd's 1-D K-Means, centroids initialised at the (j + 0.5)/k quantiles of the masked values;
    an empty cluster keeps its centroid. Returns ``(labels [P] (0 where masked out), centroids)``."""
    data = np.sort(values[mask])
    if len(data) == 0:
        return np.zeros(len(values), int), np.zeros(k, np.float32)
    index = np.clip(((np.arange(k) + 0.5) / k * len(data)).astype(int), 0, len(data) - 1)
    centroids = data[index].astype(np.float32)
    for _ in range(iters):
        labels = np.argmin(np.abs(values[:, None] - centroids[None]), axis=1)
        for j in range(k):
            members = mask & (labels == j)
            if members.any():
                centroids[j] = values[members].mean()
    labels = np.argmin(np.abs(values[:, None] - centroids[None]), axis=1)
    return np.where(mask, labels, 0), centroids


def partition(cfg, depth, known, protected, iters: int | None = None):
    """``(region [P], ratio [S], target [S])`` with slot K for unknown depth, -1 for protected."""
    iters = cfg.kmeans_iters if iters is None else iters
    k = cfg.num_regions
    free = ~protected
    labels, centroids = kmeans(depth, free & known, k, iters)
    region = np.where(free & known, labels, np.where(free, k, -1))
    size = np.array([(region == slot).sum() for slot in range(k + 1)])
    ratio = np.full(k + 1, cfg.r_min)
    nonempty = size[:k] > 0
    d_min, d_max = centroids[nonempty].min(), centroids[nonempty].max()
    if d_max > d_min:
        fraction = (centroids - d_min) / (d_max - d_min)
        ratio[:k] = np.where(nonempty, cfg.r_min + (cfg.r_max - cfg.r_min) * fraction, cfg.r_min)
    target = np.floor(ratio * size + 1e-4).astype(int)
    return region, ratio, target


def scheduled(target: np.ndarray, progress: int, window: int) -> np.ndarray:
    """Eq. (2): ⌊min(t − t0, W)/W · m_k⌋."""
    return (min(progress, window) * np.asarray(target)) // window
