"""Figures of what the compressor did: token maps over a frame, tokens over time, short animations.

A *token map* draws one view's image (RGB, or depth through a colormap) on its patch grid and over it

* the depth regions of the primary view as a tint (near → far: blue, green, orange; unknown depth:
  grey), protected patches untinted with a yellow outline;
* the merged groups: a white line wherever two adjacent patches belong to different output tokens,
  so a merged group is an area with no inner lines (and, with ``fill_groups``, a colour per group).

Everything renders with matplotlib's Agg backend (no display needed); inputs may be JAX or NumPy
arrays of a single step (no batch axis).

Example:
  >>> images = synthetic_images(cfg, t)                        # doctest: +SKIP
  >>> save_token_map("out/token_map.png", cfg, images, reduced, state)  # doctest: +SKIP
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from depthcache_jax.config import PRIMARY, DepthCacheConfig, ViewSpec  # noqa: E402

# Tint per depth region (near → far) and for the unknown-depth slot.
REGION_COLORS = ("#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2")
UNKNOWN_COLOR = "#7f7f7f"
PROTECTED_COLOR = "#ffd700"
BOUNDARY_COLOR = "white"
# Per line of `plot_tokens_over_time`, so coinciding lines stay apart.
LINE_STYLES = ("-", "--", "-.", ":")
MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def _rgba(color: str, alpha: float) -> np.ndarray:
    return np.array([*matplotlib.colors.to_rgb(color), alpha])


def view_assignment(cfg: DepthCacheConfig, assignment, view_index: int) -> np.ndarray:
    """View-local ``[N_v]`` group ids (representative patch index) from a global `Reduced.assignment`."""
    offset = cfg.view_offsets[view_index]
    count = cfg.views[view_index].num_patches
    return np.asarray(assignment)[offset : offset + count] - offset


def _image_rgb(image) -> tuple[np.ndarray, str | None]:
    """An RGB image as is; a depth map (2-D) through a colormap with holes black."""
    image = np.asarray(image)
    if image.ndim == 3:
        return image, None
    depth = image.astype(np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    if valid.any():
        low, high = np.percentile(depth[valid], [1, 99])
    else:
        low, high = 0.0, 1.0
    scaled = np.clip((depth - low) / max(high - low, 1e-6), 0, 1)
    rgb = plt.get_cmap("turbo_r")(scaled)[..., :3]
    rgb[~valid] = 0.0
    return rgb, "depth"


def _group_boundaries(groups: np.ndarray, grid: tuple[int, int]) -> list:
    """Segments between adjacent patches of different groups, in grid coordinates."""
    rows, cols = grid
    table = groups.reshape(rows, cols)
    segments = []
    for r, c in zip(*np.nonzero(table[:, 1:] != table[:, :-1]), strict=True):
        segments.append([(c + 1, r), (c + 1, r + 1)])
    for r, c in zip(*np.nonzero(table[1:, :] != table[:-1, :]), strict=True):
        segments.append([(c, r + 1), (c + 1, r + 1)])
    return segments


def _patch_outlines(selected: np.ndarray, grid: tuple[int, int]) -> list:
    rows, cols = grid
    segments = []
    for index in np.nonzero(selected)[0]:
        r, c = divmod(int(index), cols)
        segments += [
            [(c, r), (c + 1, r)],
            [(c + 1, r), (c + 1, r + 1)],
            [(c + 1, r + 1), (c, r + 1)],
            [(c, r + 1), (c, r)],
        ]
    del rows
    return segments


def draw_token_map(
    ax,
    view: ViewSpec,
    image,
    groups,
    *,
    protected=None,
    region=None,
    num_regions: int | None = None,
    fill_groups: bool = False,
    title: str | None = None,
) -> None:
    """Draws one view's token map on ``ax``.

    Args:
      ax: a matplotlib axes.
      view: the view's spec (its grid fixes the overlay).
      image: ``[H, W, 3]`` RGB (uint8 or float in [0, 1]) or ``[H, W]`` metric depth.
      groups: ``[N_v]`` view-local group id of each patch (see `view_assignment`).
      protected: ``[N_v]`` bool, patches to outline (primary view), or ``None``.
      region: ``[N_v]`` int region slot per patch (``-1`` protected, ``K`` unknown depth), or ``None``.
      num_regions: K (needed to tell the unknown slot when ``region`` is given).
      fill_groups: also give every merged group (size > 1) its own translucent colour.
      title: axes title.
    """
    rows, cols = view.grid
    rgb, _ = _image_rgb(image)
    extent = (0, cols, rows, 0)
    ax.imshow(rgb, extent=extent, interpolation="nearest")
    groups = np.asarray(groups).astype(np.int64)
    if region is not None:
        region = np.asarray(region).astype(np.int64)
        k = int(region.max()) if num_regions is None else num_regions
        tint = np.zeros((view.num_patches, 4))
        for slot in range(k):
            tint[region == slot] = _rgba(REGION_COLORS[slot % len(REGION_COLORS)], 0.35)
        tint[region == k] = _rgba(UNKNOWN_COLOR, 0.5)
        ax.imshow(tint.reshape(rows, cols, 4), extent=extent, interpolation="nearest")
    if fill_groups:
        sizes = np.bincount(groups, minlength=view.num_patches)
        colors = plt.get_cmap("tab20")(np.arange(view.num_patches) % 20)
        fill = np.zeros((view.num_patches, 4))
        merged = sizes[groups] > 1
        fill[merged] = colors[groups[merged]]
        fill[merged, 3] = 0.4
        ax.imshow(fill.reshape(rows, cols, 4), extent=extent, interpolation="nearest")
    ax.add_collection(
        LineCollection(_group_boundaries(groups, view.grid), colors=BOUNDARY_COLOR, linewidths=0.6)
    )
    if protected is not None:
        ax.add_collection(
            LineCollection(
                _patch_outlines(np.asarray(protected, bool), view.grid),
                colors=PROTECTED_COLOR,
                linewidths=1.2,
            )
        )
    ax.set_xlim(0, cols)
    ax.set_ylim(rows, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def token_map_legend(region, num_regions: int, region_depth=None) -> list:
    """Legend handles for a primary view's token map: one tint per depth region present (near →
    far, with its mean depth when ``region_depth`` is given), unknown depth, protected patches and
    the lines between merged groups."""
    region = np.asarray(region).astype(np.int64)
    handles = []
    for slot in range(num_regions):
        if not (region == slot).any():
            continue
        label = f"region {slot + 1}"
        if region_depth is not None:
            label += f" ({float(np.asarray(region_depth)[slot]):.2f} m)"
        color = REGION_COLORS[slot % len(REGION_COLORS)]
        handles.append(Patch(facecolor=_rgba(color, 0.6), edgecolor="none", label=label))
    if (region == num_regions).any():
        handles.append(Patch(facecolor=_rgba(UNKNOWN_COLOR, 0.6), label="unknown depth"))
    handles.append(Patch(facecolor="none", edgecolor=PROTECTED_COLOR, label="protected"))
    handles.append(Line2D([], [], color="0.6", linewidth=1.2, label="between merged groups"))
    return handles


def plot_token_map(
    cfg: DepthCacheConfig,
    images: Sequence,
    reduced,
    state=None,
    *,
    title: str | None = None,
    fill_groups: bool = False,
    fig: Figure | None = None,
) -> Figure:
    """One panel per view: the image with protected patches, depth regions and merged groups.

    Args:
      cfg: the compressor config (view layout).
      images: one image per view (RGB ``[H, W, 3]`` or depth ``[H, W]``).
      reduced: the step's `Reduced` (its ``assignment`` and ``mask`` are used).
      state: the `CacheState` after the step (``protected`` and ``region``), or ``None`` (then only
        the groups are drawn; e.g. for a baseline compressor). Nothing is tinted during warmup.
      title: figure title.
      fill_groups: colour every merged group too (auxiliary views always are).
      fig: draw into this figure (cleared) instead of a new one.

    With a state past warmup a legend under the panels names the depth tint (near → far, with
    each region's mean depth), unknown depth, protected patches and the group lines.
    """
    num_views = len(cfg.views)
    if fig is None:
        fig = plt.figure(figsize=(3.2 * num_views, 3.6))
    else:
        fig.clear()
    axes = fig.subplots(1, num_views, squeeze=False)[0]
    assignment = np.asarray(reduced.assignment)
    mask = np.asarray(reduced.mask)
    legend = None
    for index, (view, image, ax) in enumerate(zip(cfg.views, images, axes, strict=True)):
        groups = view_assignment(cfg, assignment, index)
        offset = cfg.view_offsets[index]
        kept = int(mask[offset : offset + view.num_patches].sum())
        label = f"{view.name}: {kept}/{view.num_patches} tokens"
        # During warmup the regions and protection do not exist yet (init's placeholders).
        warming = state is not None and int(np.asarray(getattr(state, "phase", 1))) == 0
        primary = view.role == PRIMARY and state is not None and not warming
        draw_token_map(
            ax,
            view,
            image,
            groups,
            protected=np.asarray(state.protected) if primary else None,
            region=np.asarray(state.region) if primary else None,
            num_regions=cfg.num_regions,
            fill_groups=fill_groups or view.role != PRIMARY,
            title=label,
        )
        if primary:
            legend = token_map_legend(
                state.region, cfg.num_regions, getattr(state, "region_depth", None)
            )
    if title:
        fig.suptitle(title, fontsize=10)
    if legend:
        fig.legend(handles=legend, loc="lower center", ncol=min(len(legend), 4), fontsize=7)
        fig.tight_layout(rect=(0, 0.06 * (1 + (len(legend) - 1) // 4), 1, 1))
    else:
        fig.tight_layout()
    return fig


def save_token_map(path: str, cfg: DepthCacheConfig, images, reduced, state=None, **kwargs) -> str:
    """`plot_token_map` written to ``path`` (PNG); returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig = plot_token_map(cfg, images, reduced, state, **kwargs)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_tokens_over_time(
    counts,
    *,
    total: int | None = None,
    events: Mapping[str, Sequence[int]] | None = None,
    title: str | None = "Visual tokens per step",
    xlabel: str = "step",
    ax=None,
) -> Figure:
    """Tokens per step, one line per run.

    Args:
      counts: ``[T]`` counts, or a mapping name → ``[T]`` (e.g. ``{"DepthCache": ..., "full": ...}``).
      total: N_total, drawn as a dashed line (the uncompressed count).
      events: name → steps to mark with vertical lines (e.g. ``{"restore": [15], "re-init": [42]}``).
      title: axes title.
      xlabel: x-axis label (``"model call"`` for the closed loop).
      ax: draw on this axes instead of a new figure.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.2))
    else:
        fig = ax.figure
    series = counts if isinstance(counts, Mapping) else {"tokens": counts}
    # Lines often coincide (identity and a compressor that stays at full resolution): each later
    # line is thinner and drawn on top, with its own dash pattern and markers, so one hidden under
    # another still shows around and between them.
    for rank, (name, values) in enumerate(series.items()):
        values = np.asarray(values)
        ax.plot(
            np.arange(len(values)),
            values,
            label=name,
            linewidth=max(3.0 - 0.7 * rank, 0.8),
            linestyle=LINE_STYLES[rank % len(LINE_STYLES)],
            marker=MARKERS[rank % len(MARKERS)],
            markersize=max(6.0 - rank, 3.0),
            markevery=(rank, max(len(values) // 12, len(series))),
            alpha=0.9,
            zorder=2 + rank,
        )
    if total is not None:
        ax.axhline(total, color="black", linestyle="--", linewidth=0.8, label=f"N = {total}")
    styles = ("red", "purple", "teal", "brown")
    for (name, steps), color in zip((events or {}).items(), styles, strict=False):
        for n, when in enumerate(steps):
            ax.axvline(when, color=color, alpha=0.5, linewidth=1, label=name if n == 0 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("visual tokens")
    ax.set_ylim(0, 1.08 * total if total else None)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return fig


def save_tokens_over_time(path: str, counts, **kwargs) -> str:
    """`plot_tokens_over_time` written to ``path`` (PNG); returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig = plot_tokens_over_time(counts, **kwargs)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_token_map_animation(
    path: str,
    cfg: DepthCacheConfig,
    images: Sequence[Sequence],
    reduced: Sequence,
    states: Sequence | None = None,
    *,
    titles: Sequence[str] | None = None,
    fps: int = 5,
) -> str:
    """An animated GIF (matplotlib's PillowWriter) of the token map over an episode.

    Args:
      path: output ``.gif`` path.
      cfg: the compressor config.
      images: per frame, one image per view.
      reduced: per frame, a single-step `Reduced` (or anything with ``assignment`` and ``mask``).
      states: per frame, the `CacheState` after the step, or ``None``.
      titles: per frame, a title (e.g. the step number and token count).
      fps: frames per second.
    """
    from matplotlib.animation import PillowWriter

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig = plt.figure(figsize=(3.2 * len(cfg.views), 3.6))
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, path, dpi=80):
        for index, (frame_images, frame_reduced) in enumerate(zip(images, reduced, strict=True)):
            plot_token_map(
                cfg,
                frame_images,
                frame_reduced,
                None if states is None else states[index],
                title=None if titles is None else titles[index],
                fig=fig,
            )
            writer.grab_frame()
    plt.close(fig)
    return path
