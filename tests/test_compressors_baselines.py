"""Each baseline does what its paper says; the registry, the retention knobs and the ablations.

* ToMe-uniform against a NumPy implementation of ToMe's bipartite soft matching
  (``shared/reference/peers.md``: alternate A/B split, best partner by cosine, top-r sources merge,
  size-weighted means), compared as groups and sizes on continuous random tokens;
* random drop keeps exactly ⌈ρ·N_v⌉ per view, a different subset each step, reproducibly;
* 2×2 pooling outputs block means of size 4, pools the least-varying blocks, and is full pooling at
  ρ = 0.25;
* FastV keeps ⌈ρ·N⌉ image tokens, and the model run with its settings keeps exactly the top-k by
  the layer-(K−1) text→image attention of a NumPy reference forward pass;
* identity is exact; each DepthCache ablation differs from the default in exactly its one switch.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import pathlib

import chex
import fakes
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from depthcache_jax import compressors
from depthcache_jax.compressors import fastv, pool, random_drop, tome_uniform
from depthcache_jax.config import ABLATIONS, DepthCacheConfig, ViewSpec
from depthcache_jax.types import Frame, check_state

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
REQUIRED = (
    "depthcache",
    "identity",
    "fastv",
    "tome_uniform",
    "random",
    "pool2x2",
    "depthcache_no_partition",
    "depthcache_no_protection",
    "depthcache_no_progressive",
    "depthcache_no_reinit",
    "depthcache_no_aux",
)


def views_with_grid(rows: int, cols: int | None = None, dim: int = 8):
    cols = rows if cols is None else cols
    depth = (rows * 2, cols * 2)
    return (
        ViewSpec("base_0_rgb", "primary", (rows, cols), dim, depth),
        ViewSpec("left_wrist_0_rgb", "auxiliary", (rows, cols), dim, depth),
    )


@functools.cache
def jit_step(compressor: compressors.Compressor):
    return jax.jit(compressor.step, compiler_options=FAST_COMPILE)


def frame_with_tokens(views, tokens) -> Frame:
    frame = fakes.fake_frame(views, np.random.default_rng(0))
    return frame.replace(tokens=tuple(jnp.asarray(t, jnp.float32) for t in tokens))


def random_tokens(views, seed: int):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(v.num_patches, v.token_dim)).astype(np.float32) for v in views]


def view_slices(views):
    offsets = np.cumsum([0] + [v.num_patches for v in views])
    return [slice(a, b) for a, b in zip(offsets[:-1], offsets[1:])]


# ---- registry -----------------------------------------------------------------------------------


def test_registry_lists_every_required_name_sorted():
    names = compressors.names()
    assert names == sorted(names)
    assert set(REQUIRED) <= set(names)
    for name in names:
        compressor = compressors.get(name)
        assert compressor.name == name and compressor.kind in compressors.KINDS
        assert compressor.views == compressor.config.views
        hash(compressor)


def test_get_applies_overrides_and_rejects_unknown_ones():
    small = fakes.small_views()
    compressor = compressors.get("random", views=small, retention=0.5, seed=7)
    assert compressor.config.views == small and compressor.config.seed == 7
    assert compressors.get("random", views=small, retention=0.5, seed=7) == compressor
    with pytest.raises(KeyError, match="unknown compressor"):
        compressors.get("fastv2")
    with pytest.raises(TypeError, match="unknown config field"):
        compressors.get("identity", retention=0.5)


BASELINES = ("identity", "tome_uniform", "random", "pool2x2", "fastv")
BAD_BASELINE_VALUES = [
    *((name, "views", bad) for name in BASELINES for bad in ((), "base")),
    ("tome_uniform", "retention", 0.0),
    ("tome_uniform", "retention", "0.5"),
    ("tome_uniform", "retention", float("nan")),
    ("random", "retention", 1.5),
    ("random", "seed", 1.5),
    ("random", "seed", "3"),
    ("pool2x2", "retention", -0.25),
    ("pool2x2", "block_order", "random"),
    ("fastv", "retention", None),
    ("fastv", "prune_layer", 0),
    ("fastv", "prune_layer", 2.0),
]


@pytest.mark.parametrize(("name", "field", "value"), BAD_BASELINE_VALUES)
def test_baseline_config_values_are_checked_naming_the_field(name, field, value):
    owner = type(compressors.get(name).config).__name__
    with pytest.raises(ValueError, match=rf"{owner}\.{field}: expected"):
        compressors.get(name, **{field: value})


def test_baseline_fields_all_have_rejected_values():
    for name in BASELINES:
        fields = {f.name for f in dataclasses.fields(compressors.get(name).config)}
        assert fields == {f for n, f, _ in BAD_BASELINE_VALUES if n == name}, name


def test_equal_compressors_share_a_jit_cache_as_static_arguments():
    traces = []

    @functools.partial(jax.jit, static_argnums=0, compiler_options=FAST_COMPILE)
    def run(compressor, state, frame):
        traces.append(compressor.name)
        return compressor.step(state, frame)

    views = fakes.small_views()
    frame = fakes.fake_frame(views, np.random.default_rng(0))
    first = compressors.get("identity", views=views)
    second = compressors.get("identity", views=views)  # a distinct but equal object
    assert first is not second and first == second
    run(first, first.init(), frame)
    run(second, second.init(), frame)
    assert len(traces) == 1
    run(compressors.get("tome_uniform", views=views), first.init(), frame)
    assert len(traces) == 2


def test_model_prune_only_for_model_kind():
    for name in compressors.names():
        compressor = compressors.get(name)
        prune = compressor.model_prune()
        if compressor.kind == compressors.MODEL:
            assert (prune.layer, prune.keep) == (2, 308)
            assert compressor.model_prune(768).keep == compressors.kept_count(768, 0.6)
        else:
            assert prune is None


def test_register_a_user_compressor():
    def factory():
        base = compressors.get("identity")
        return dataclasses.replace(base, name="my_identity")

    compressors.register("my_identity_for_test", factory)
    try:
        assert "my_identity_for_test" in compressors.names()
        assert compressors.get("my_identity_for_test").name == "my_identity_for_test"
        with pytest.raises(KeyError, match="already registered"):
            compressors.register("my_identity_for_test", factory)
    finally:
        from depthcache_jax.compressors import registry

        registry._REGISTRY.pop("my_identity_for_test")


def test_configs_file_selects_every_name():
    path = pathlib.Path(__file__).resolve().parents[1] / "configs" / "compressors.py"
    spec = importlib.util.spec_from_file_location("configs_compressors", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for name in compressors.names():
        assert module.get_config(name) == compressors.get(name)
        assert module.get_config(f"{name}:small=True").views == module.small_views()
    assert module.get_config("tome_uniform:retention=0.5").config.retention == 0.5


# ---- DepthCache and its ablations ------------------------------------------------------------------


def test_depthcache_entries_wrap_the_core_and_each_ablation_flips_one_switch():
    default = compressors.get("depthcache").config
    assert default == DepthCacheConfig()
    fields = [f.name for f in dataclasses.fields(DepthCacheConfig)]
    for ablation, switches in ABLATIONS.items():
        compressor = compressors.get(f"depthcache_{ablation}")
        assert compressor.kind == compressors.MERGE
        changed = [f for f in fields if getattr(compressor.config, f) != getattr(default, f)]
        assert changed == list(switches), (ablation, changed)
        assert len(changed) == 1 and changed[0].startswith("use_")
        assert getattr(compressor.config, changed[0]) is False
        # A small layout keeps the switch.
        small = compressors.get(f"depthcache_{ablation}", views=fakes.small_views())
        assert getattr(small.config, changed[0]) is False


# ---- identity ---------------------------------------------------------------------------------------


def test_identity_is_exact():
    views = fakes.small_views()
    compressor = compressors.get("identity", views=views)
    frame = fakes.fake_frame(views, np.random.default_rng(3))
    reduced, state = jit_step(compressor)(compressor.init(), frame)
    np.testing.assert_array_equal(reduced.tokens, jnp.concatenate(frame.tokens))
    assert bool(reduced.mask.all()) and int(reduced.num_tokens) == 32
    np.testing.assert_array_equal(reduced.sizes, 1)
    np.testing.assert_array_equal(reduced.assignment, np.arange(32))
    assert int(state.frame) == 1


# ---- ToMe-uniform ---------------------------------------------------------------------------------


def tome_reference(tokens: np.ndarray, keep: int) -> np.ndarray:
    """ToMe bipartite soft matching (peers.md steps 1–7), rounds until ``keep`` tokens remain.

    Tokens are held as groups {representative: members}; a destination keeps its representative.
    Each round orders the current tokens by representative (our raster bookkeeping, step 8), splits
    them alternately into A and B, merges the r = min(wanted, ⌊T/2⌋) most similar A tokens into their
    best B partner. Returns the assignment (patch → representative).
    """
    x = tokens.astype(np.float64)
    groups = {i: [i] for i in range(len(x))}
    while len(groups) > keep:
        reps = sorted(groups)
        r = min(len(groups) - keep, len(reps) // 2)
        if r <= 0:
            break
        metric = np.stack([x[groups[rep]].mean(axis=0) for rep in reps])
        metric = metric / np.maximum(np.linalg.norm(metric, axis=1, keepdims=True), 1e-12)
        side_a, side_b = reps[0::2], reps[1::2]
        scores = metric[0::2] @ metric[1::2].T
        node_max, node_idx = scores.max(axis=1), scores.argmax(axis=1)
        for source in np.argsort(-node_max, kind="stable")[:r]:
            groups[side_b[node_idx[source]]] += groups.pop(side_a[source])
    assignment = np.empty(len(x), np.int64)
    for rep, members in groups.items():
        assignment[members] = rep
    return assignment


TOME_CASES = [((4, 4), 0.6), ((4, 4), 0.25), ((8, 8), 0.3), ((6, 4), 0.5)]


@pytest.mark.parametrize(("grid", "retention"), TOME_CASES)
@given(seed=st.integers(0, 2**31 - 1))
def test_tome_uniform_matches_numpy_bipartite_soft_matching(grid, retention, seed):
    views = views_with_grid(*grid)
    compressor = compressors.get("tome_uniform", views=views, retention=retention)
    tokens = random_tokens(views, seed)
    reduced, _ = jit_step(compressor)(compressor.init(), frame_with_tokens(views, tokens))
    assignment = np.asarray(reduced.assignment)
    sizes = np.asarray(reduced.sizes)
    for view_tokens, where, keep in zip(
        tokens, view_slices(views), compressor.config.keep_per_view()
    ):
        expected = tome_reference(view_tokens, keep) + where.start
        np.testing.assert_array_equal(assignment[where], expected)
        np.testing.assert_array_equal(
            sizes[where], np.bincount(expected - where.start, minlength=len(expected))
        )
        assert int(reduced.mask[where].sum()) == keep


def test_tome_rounds_needed():
    assert tome_uniform.rounds_needed(256, 154) == 1
    assert tome_uniform.rounds_needed(256, 64) == 2
    assert tome_uniform.rounds_needed(256, 63) == 3
    assert tome_uniform.rounds_needed(16, 16) == 0


# ---- random drop ------------------------------------------------------------------------------------


def test_random_drop_keeps_exact_count_new_subset_each_step_reproducibly():
    views = fakes.small_views()
    compressor = compressors.get("random", views=views, retention=0.6, seed=5)
    step = jit_step(compressor)
    frames = fakes.fake_episode(views, 6, seed=4)

    def masks(comp):
        state, out = comp.init(), []
        for frame in frames:
            reduced, state = jit_step(comp)(state, frame)
            out.append(np.asarray(reduced.mask))
        return np.stack(out)

    first = masks(compressor)
    for mask in first:
        for where, view in zip(view_slices(views), views):
            assert mask[where].sum() == compressors.kept_count(view.num_patches, 0.6) == 10
    assert len({m.tobytes() for m in first}) == len(first), "the subset did not change"
    np.testing.assert_array_equal(masks(compressor), first)  # same seed → same episode
    other = compressors.get("random", views=views, retention=0.6, seed=6)
    assert not np.array_equal(masks(other), first)
    del step


def test_random_drop_is_uniform_over_patches():
    views = views_with_grid(4)
    config = random_drop.RandomDropConfig(views=views, retention=0.5, seed=1)
    frame = fakes.fake_frame(views, np.random.default_rng(0))

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def frequencies(state):
        def body(state, _):
            reduced, state = random_drop.step(config, state, frame)
            return state, reduced.mask

        _, masks = jax.lax.scan(body, state, None, length=400)
        return masks.mean(axis=0)

    freq = np.asarray(frequencies(random_drop.init(config)))
    # Each patch is kept with probability 8/16; 400 draws: std 0.025.
    np.testing.assert_allclose(freq, 0.5, atol=0.1)


def test_random_drop_per_robot_seeds_under_vmap():
    views = fakes.small_views()
    config = random_drop.RandomDropConfig(views=views)
    states = jax.vmap(lambda seed: random_drop.init(config, seed))(jnp.arange(3))
    frame = fakes.fake_frame(views, np.random.default_rng(0))
    frames = fakes.stack([frame] * 3)
    batched = jax.vmap(functools.partial(random_drop.step, config))
    reduced, _ = jax.jit(batched, compiler_options=FAST_COMPILE)(states, frames)
    masks = np.asarray(reduced.mask)
    assert len({m.tobytes() for m in masks}) == 3


def test_random_drop_takes_a_per_episode_key_and_others_ignore_it():
    views = fakes.small_views()
    compressor = compressors.get("random", views=views)
    frame = fakes.fake_frame(views, np.random.default_rng(0))
    step = jit_step(compressor)

    def mask(state):
        return np.asarray(step(state, frame)[0].mask)

    typed = jax.random.key(11)
    raw = jax.random.key_data(typed)
    np.testing.assert_array_equal(mask(compressor.init(key=typed)), mask(compressor.init(key=raw)))
    assert not np.array_equal(
        mask(compressor.init(key=jax.random.key(1))), mask(compressor.init(key=jax.random.key(2)))
    )
    np.testing.assert_array_equal(mask(compressor.init()), mask(compressor.init(key=None)))
    batch = jax.vmap(lambda k: compressor.init(key=k))(jax.random.split(jax.random.key(0), 3))
    check_state(jax.eval_shape(compressor.init), jax.tree.map(lambda x: x[0], batch))
    for name in ("identity", "tome_uniform", "pool2x2", "fastv", "depthcache"):
        other = compressors.get(name, views=views)
        assert not other.randomized
        chex.assert_trees_all_equal(other.init(key=jax.random.key(3)), other.init())


# ---- 2x2 pooling ------------------------------------------------------------------------------------


def test_pool_full_pooling_at_quarter_retention_gives_block_means():
    views = (ViewSpec("base_0_rgb", "primary", (16, 16), 4, (16, 16)),)
    compressor = compressors.get("pool2x2", views=views, retention=0.25)
    tokens = random_tokens(views, 0)
    reduced, _ = jit_step(compressor)(compressor.init(), frame_with_tokens(views, tokens))
    mask = np.asarray(reduced.mask)
    assert mask.sum() == 64 and np.all(np.asarray(reduced.sizes)[mask] == 4)
    grid = tokens[0].reshape(8, 2, 8, 2, 4)
    expected = grid.mean(axis=(1, 3)).reshape(64, 4)
    corners = pool.block_members((16, 16))[:, 0]
    np.testing.assert_array_equal(np.flatnonzero(mask), np.sort(corners))
    np.testing.assert_allclose(np.asarray(reduced.tokens)[corners], expected, rtol=1e-6, atol=1e-6)


def test_pool_pools_the_least_varying_blocks_first():
    views = (ViewSpec("base_0_rgb", "primary", (4, 4), 4, (8, 8)),)
    tokens = random_tokens(views, 1)[0]
    members = pool.block_members((4, 4))
    calm = members[2]  # block 2 (bottom-left) is constant: zero variance
    tokens[calm] = tokens[calm[0]]
    # ρ = 0.8: keep ⌈12.8⌉ = 13, ⌊3/3⌋ = 1 block pooled.
    compressor = compressors.get("pool2x2", views=views, retention=0.8)
    reduced, _ = jit_step(compressor)(compressor.init(), frame_with_tokens(views, [tokens]))
    assignment = np.asarray(reduced.assignment)
    np.testing.assert_array_equal(assignment[calm], calm[0])
    assert int(reduced.num_tokens) == 13 and int(reduced.sizes[calm[0]]) == 4

    spread = compressors.get("pool2x2", views=views, retention=0.25, block_order="spread")
    reduced, _ = jit_step(spread)(spread.init(), frame_with_tokens(views, [tokens]))
    assert int(reduced.num_tokens) == 4


def pool_reference(tokens: np.ndarray, grid: tuple[int, int], retention: float) -> np.ndarray:
    """NumPy 2×2 pooling of the least-varying blocks: the assignment (patch → block corner)."""
    rows, cols = grid
    keep = compressors.kept_count(rows * cols, retention)
    blocks = [
        [r * cols + c, r * cols + c + 1, (r + 1) * cols + c, (r + 1) * cols + c + 1]
        for r in range(0, rows - 1, 2)
        for c in range(0, cols - 1, 2)
    ]
    count = min(len(blocks), (rows * cols - keep) // 3)
    x = tokens.astype(np.float64)
    spread = [((x[b] - x[b].mean(axis=0)) ** 2).sum() / 4 for b in blocks]
    assignment = np.arange(rows * cols)
    for index in np.argsort(spread, kind="stable")[:count]:
        assignment[blocks[index]] = blocks[index][0]
    return assignment


@pytest.mark.parametrize(("grid", "retention"), [((4, 4), 0.6), ((6, 8), 0.45), ((5, 7), 0.3)])
@given(seed=st.integers(0, 2**31 - 1))
def test_pool_matches_numpy_reference(grid, retention, seed):
    views = (ViewSpec("base_0_rgb", "primary", grid, 8, (grid[0] * 2, grid[1] * 2)),)
    compressor = compressors.get("pool2x2", views=views, retention=retention)
    tokens = random_tokens(views, seed)
    reduced, _ = jit_step(compressor)(compressor.init(), frame_with_tokens(views, tokens))
    np.testing.assert_array_equal(reduced.assignment, pool_reference(tokens[0], grid, retention))


def test_pool_odd_grid_leaves_the_last_row_and_column():
    views = (ViewSpec("base_0_rgb", "primary", (5, 5), 4, (10, 10)),)
    compressor = compressors.get("pool2x2", views=views, retention=0.2)
    reduced, _ = jit_step(compressor)(
        compressor.init(), frame_with_tokens(views, random_tokens(views, 2))
    )
    assignment = np.asarray(reduced.assignment).reshape(5, 5)
    np.testing.assert_array_equal(assignment[4], np.arange(20, 25))
    np.testing.assert_array_equal(assignment[:, 4], np.arange(4, 25, 5))
    assert int(reduced.num_tokens) == 25 - 3 * 4


# ---- retention knobs ------------------------------------------------------------------------------


@pytest.mark.parametrize("retention", [0.25, 0.4, 0.5, 0.6, 0.68, 0.75, 1.0])
def test_retention_gives_matched_counts(retention):
    views = views_with_grid(8)
    per_view = [compressors.kept_count(v.num_patches, retention) for v in views]
    frame = fakes.fake_frame(views, np.random.default_rng(0))
    for name in ("tome_uniform", "random", "pool2x2"):
        compressor = compressors.get(name, views=views, retention=retention)
        reduced, _ = jit_step(compressor)(compressor.init(), frame)
        mask = np.asarray(reduced.mask)
        counts = [int(mask[where].sum()) for where in view_slices(views)]
        if name == "pool2x2":  # granularity 3: never fewer, at most 2 more
            assert all(0 <= c - k <= 2 for c, k in zip(counts, per_view)), (counts, per_view)
        else:
            assert counts == per_view, (name, counts, per_view)
    fastv_config = compressors.get("fastv", views=views, retention=retention).config
    assert fastv_config.keep == compressors.kept_count(128, retention)


def test_kept_count_rule():
    assert compressors.kept_count(256, 0.6) == 154
    assert compressors.kept_count(512, 0.6) == 308
    assert compressors.kept_count(256, 0.25) == 64
    assert compressors.kept_count(10, 0.01) == 1
    assert compressors.get("fastv").config.keep == 308
    with pytest.raises(ValueError, match="retention"):
        compressors.get("random", retention=0.0)


# ---- FastV ---------------------------------------------------------------------------------------


def test_fastv_passes_all_tokens_and_exposes_prune_settings():
    views = fakes.small_views()
    compressor = compressors.get("fastv", views=views, retention=0.5)
    assert compressor.kind == compressors.MODEL
    frame = fakes.fake_frame(views, np.random.default_rng(0))
    reduced, _ = jit_step(compressor)(compressor.init(), frame)
    assert bool(reduced.mask.all())
    np.testing.assert_array_equal(reduced.tokens, jnp.concatenate(frame.tokens))
    assert compressor.config.prune_layer == 2 and compressor.config.keep == 16
    assert compressor.config.keep_for(48) == 24
    prune = compressor.config.model_prune()
    assert (prune.layer, prune.keep) == (2, 16)


@pytest.mark.parametrize("keep", [1, 7, 20, 32])
@given(seed=st.integers(0, 2**31 - 1))
def test_fastv_keep_mask_is_top_k(keep, seed):
    scores = np.random.default_rng(seed).random(32).astype(np.float32)
    mask = np.asarray(jax.jit(fastv.keep_mask, static_argnums=1)(jnp.asarray(scores), keep))
    expected = np.zeros(32, bool)
    expected[np.argsort(-scores, kind="stable")[:keep]] = True
    np.testing.assert_array_equal(mask, expected)


def test_fastv_settings_make_the_model_keep_top_attention_tokens():
    """The tiny pi0.5 (3 layers so that K = 2 < depth) run with the compressor's prune hook."""
    from models_reference import prefix_attention

    from depthcache_jax import models

    tiny = models.get_config("tiny")
    config = tiny.replace(
        prefix_expert=dataclasses.replace(tiny.prefix_expert, depth=3),
        action_expert=dataclasses.replace(tiny.action_expert, depth=3),
    )
    # Outer jits with XLA's optimisations off: the tiny model compiles in seconds, not a minute.
    init = jax.jit(models.init_params, static_argnums=0, compiler_options=FAST_COMPILE)
    params = init(config, jax.random.key(0))
    rng = np.random.default_rng(0)
    cameras = ("base_0_rgb", "left_wrist_0_rgb")
    grid = int(np.sqrt(config.tokens_per_camera))
    # FastV ranks whatever image tokens it gets; random ones stand in for SigLIP's output.
    encoded = [rng.normal(size=(grid * grid, config.width)).astype(np.float32) for _ in cameras]
    views = (
        ViewSpec(cameras[0], "primary", (grid, grid), config.width, (32, 32)),
        ViewSpec(cameras[1], "auxiliary", (grid, grid), config.width, (32, 32)),
    )
    compressor = compressors.get("fastv", views=views)  # ρ = 0.6, K = 2
    frame = frame_with_tokens(views, encoded)
    reduced, _ = compressor.step(compressor.init(), frame)
    prune = compressor.config.model_prune()
    assert (prune.layer, prune.keep) == (2, compressors.kept_count(2 * grid * grid, 0.6))

    text_tokens = jnp.asarray(rng.integers(1, config.vocab_size, (1, 12)), jnp.int32)
    text_mask = jnp.ones((1, 12), bool)
    image_tokens, image_mask = reduced.tokens[None], reduced.mask[None]
    image_positions = reduced.positions[None]
    sample = jax.jit(
        functools.partial(models.sample_actions, config, prune=prune),
        compiler_options=FAST_COMPILE,
    )
    _, _, kept = sample(
        params, image_tokens, image_mask, image_positions, text_tokens, text_mask, jax.random.key(1)
    )
    positions = np.asarray(models.prefix_positions(image_mask, text_mask, image_positions)[0])
    reference = prefix_attention(
        config, params, image_tokens, np.asarray(image_mask), text_tokens, np.asarray(text_mask),
        positions,
    )  # fmt: skip
    expected = np.asarray(fastv.keep_mask(jnp.asarray(reference[prune.layer - 1, 0]), prune.keep))
    np.testing.assert_array_equal(np.asarray(kept[0]), expected)
    assert int(np.asarray(kept).sum()) == prune.keep
