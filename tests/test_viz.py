"""Figures: token map, tokens over time, animation (smoke tests on a tiny layout)."""

import functools

import jax
import numpy as np

from depthcache_jax import DepthCacheConfig, ViewSpec, init, step, viz
from depthcache_jax.synthetic import make_episode, synthetic_images


@functools.cache
def _run(cfg, steps):
    frames = make_episode(cfg, jax.random.key(0), steps)
    compress = jax.jit(step, static_argnums=0)
    state, out = init(cfg), []
    for t in range(steps):
        reduced, state = compress(cfg, state, jax.tree.map(lambda x, t=t: x[t], frames))
        out.append((jax.device_get(reduced), jax.device_get(state)))
    return out


def _cfg():
    views = (
        ViewSpec("base_0_rgb", "primary", (4, 4), 8, (16, 16)),
        ViewSpec("left_wrist_0_rgb", "auxiliary", (4, 4), 8, None),
    )
    return DepthCacheConfig(views=views)


def test_group_boundaries_and_view_assignment():
    cfg = _cfg()
    # Patches 0 and 1 merged into one token; everything else a singleton.
    assignment = np.arange(cfg.num_tokens)
    assignment[1] = 0
    groups = viz.view_assignment(cfg, assignment, 0)
    segments = viz._group_boundaries(groups, (4, 4))
    # 4x4 grid: 12 vertical + 12 horizontal inner edges, minus the one inside the merged pair.
    assert len(segments) == 23
    np.testing.assert_array_equal(viz.view_assignment(cfg, assignment, 1), np.arange(16))


def test_writes_png_and_gif(tmp_path):
    cfg = _cfg()
    run = _run(cfg, 8)
    reduced, state = run[-1]
    images = synthetic_images(cfg, 7)
    png = viz.save_token_map(str(tmp_path / "map.png"), cfg, images, reduced, state, title="t")
    with open(png, "rb") as handle:
        assert handle.read(8) == b"\x89PNG\r\n\x1a\n"
    # A depth map renders too, and a state is optional (baselines have none).
    depth_images = (np.linspace(0.5, 2.0, 256).reshape(16, 16), images[1])
    viz.save_token_map(str(tmp_path / "depth.png"), cfg, depth_images, reduced, None)
    counts = [int(r.num_tokens) for r, _ in run]
    plot = viz.save_tokens_over_time(
        str(tmp_path / "tokens.png"),
        {"a": counts, "b": counts[::-1]},
        total=32,
        events={"restore": [3]},
    )
    assert (tmp_path / "tokens.png").stat().st_size > 1000 and plot.endswith("tokens.png")
    gif = viz.save_token_map_animation(
        str(tmp_path / "map.gif"),
        cfg,
        [synthetic_images(cfg, t) for t in range(3)],
        [r for r, _ in run[:3]],
        [s for _, s in run[:3]],
        titles=["0", "1", "2"],
    )
    with open(gif, "rb") as handle:
        assert handle.read(3) == b"GIF"


def test_token_map_legend_names_the_depth_tint():
    cfg = _cfg()
    reduced, state = _run(cfg, 8)[-1]
    assert int(state.phase) == 1, "the test needs a state past warmup"
    fig = viz.plot_token_map(cfg, synthetic_images(cfg, 7), reduced, state)
    labels = [text.get_text() for text in fig.legends[0].get_texts()]
    regions = np.unique(np.asarray(state.region))
    expected = [
        f"region {k + 1} ({float(state.region_depth[k]):.2f} m)"
        for k in regions
        if 0 <= k < cfg.num_regions
    ]
    assert labels[: len(expected)] == expected and expected
    assert labels[-2:] == ["protected", "between merged groups"]
    # No regions to name during warmup or without a state (a baseline).
    assert not viz.plot_token_map(cfg, synthetic_images(cfg, 7), reduced, None).legends


def test_coinciding_lines_stay_visible():
    counts = [32] * 10 + [20] * 30
    fig = viz.plot_tokens_over_time({"a": counts, "b": counts, "c": counts}, total=32)
    lines = fig.axes[0].get_lines()[:3]
    assert len({(line.get_linestyle(), line.get_marker()) for line in lines}) == 3
    widths = [line.get_linewidth() for line in lines]
    assert widths == sorted(widths, reverse=True) and len(set(widths)) == 3
    # Markers at different calls, so a line drawn under another still shows its own.
    offsets = [line.get_markevery()[0] for line in lines]
    step = lines[0].get_markevery()[1]
    assert len({offset % step for offset in offsets}) == 3
