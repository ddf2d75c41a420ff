"""cache.init/step: the state transitions of Sec. III as properties, on a small layout.

Layout (tests/core_helpers.py): primary 4x4 patches with 16x16 depth, a 4x4 wrist view without
depth, tokens of width 8. N = 5 warmup frames, W = 5, K = 3. The counts of the stages are checked
on pi0.5's 16x16 grid (`wide_config`), where most patches are free and partition, eq. (1) and
eq. (2) move dozens of tokens, against the NumPy reference of tests/core_reference.py.
"""

import dataclasses
import functools

import chex
import core_reference as ref
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from core_helpers import (
    attention_on,
    blob_attention,
    grasp_chunk,
    make_frame,
    scene_depth,
    small_config,
    transit_chunk,
    wide_config,
    wide_scene_depth,
)
from hypothesis import given
from hypothesis import strategies as st

import depthcache_jax as dc
from depthcache_jax import compressors
from depthcache_jax.types import AUX_FULL, AUX_MERGE, MERGING, PROTECTED, WARMUP

CFG = small_config()
P = CFG.primary.num_patches


@functools.cache
def jitted(cfg):
    return jax.jit(functools.partial(dc.step, cfg))


def run(cfg, frames, state=None):
    """Steps through ``frames``; returns the list of (reduced, state) after each."""
    state = dc.init(cfg) if state is None else state
    out = []
    for frame in frames:
        reduced, state = jitted(cfg)(state, frame)
        out.append((reduced, state))
    return out


def primary_count(reduced, cfg=CFG):
    start = cfg.view_offsets[cfg.primary_index]
    return int(np.asarray(reduced.mask)[start : start + cfg.primary.num_patches].sum())


def check_invariants(cfg, frame, reduced, state):
    """Invariants that hold after every step."""
    mask = np.asarray(reduced.mask)
    sizes = np.asarray(reduced.sizes)
    assignment = np.asarray(reduced.assignment)
    tokens = np.asarray(reduced.tokens)
    assert np.isfinite(tokens).all()
    assert int(reduced.num_tokens) == mask.sum()
    patch_tokens = np.concatenate([np.asarray(t) for t in frame.tokens])
    for view, start in zip(cfg.views, cfg.view_offsets, strict=True):
        stop = start + view.num_patches
        assert sizes[start:stop][mask[start:stop]].sum() == view.num_patches
        assert ((assignment[start:stop] >= start) & (assignment[start:stop] < stop)).all()
    assert mask[assignment].all(), "every patch belongs to a valid output token"
    for slot in np.flatnonzero(mask):
        members = np.flatnonzero(assignment == slot)
        assert len(members) == sizes[slot]
        np.testing.assert_allclose(tokens[slot], patch_tokens[members].mean(0), atol=1e-5)
    start = cfg.view_offsets[cfg.primary_index]
    for patch in np.flatnonzero(np.asarray(state.protected)):
        assert sizes[start + patch] == 1 and assignment[start + patch] == start + patch


def static_episode(cfg, steps, seed=0, attention=None, actions=None, depth=None):
    rng = np.random.default_rng(seed)
    attention = attention_on(cfg, [9]) if attention is None else attention
    return [
        make_frame(cfg, rng, depth=depth, attention=attention, actions=actions)
        for _ in range(steps)
    ]


def test_init_shapes_and_warmup_passthrough():
    state = dc.init(CFG)
    assert state.assignment.shape == (P,)
    assert state.depth_history.shape == (CFG.history, P)
    results = run(CFG, static_episode(CFG, CFG.warmup_frames))
    for t, (reduced, state) in enumerate(results):
        assert int(reduced.num_tokens) == CFG.num_tokens, "warmup passes every token"
        assert int(state.phase) == (MERGING if t == CFG.warmup_frames - 1 else WARMUP)


def test_token_count_follows_eq2_through_the_window():
    frames = static_episode(CFG, CFG.warmup_frames + CFG.merge_window + 3)
    results = run(CFG, frames)
    init_state = results[CFG.warmup_frames - 1][1]
    target = np.asarray(init_state.region_target)
    assert target.sum() > 0
    for t in range(CFG.merge_window + 3):
        reduced, state = results[CFG.warmup_frames + t]
        progress = min(t + 1, CFG.merge_window)
        expected = P - ((progress * target) // CFG.merge_window).sum()
        assert primary_count(reduced) == expected, f"frame t0+{t + 1}"
        np.testing.assert_array_equal(state.region_merged, (progress * target) // CFG.merge_window)


def test_protected_patches_are_attention_and_edges():
    depth = scene_depth()
    frames = static_episode(
        CFG, CFG.warmup_frames, attention=attention_on(CFG, [12, 15]), depth=depth
    )
    state = run(CFG, frames)[-1][1]
    protected = np.asarray(state.protected)
    # By hand: the wall/table border (pixel rows 3|4) marks patch rows 0 and 1; the 0.5 m box
    # (pixel rows 8-11, cols 0-3) is patch 8, its outline also marks 4, 9 and 12 (4-neighbours).
    edges = {*range(8), 8, 9, 12}
    attended = {12, 15}
    assert set(np.flatnonzero(protected).tolist()) == edges | attended
    assert set(np.flatnonzero(state.attention_protected).tolist()) == attended
    assert (np.asarray(state.region)[protected] == PROTECTED).all()
    assert (np.asarray(state.region)[~protected] >= 0).all()


@st.composite
def episodes(draw):
    """Random scenes: arm sweeps, target moves, holes, carrying, wrist chunks, random attention."""
    seed = draw(st.integers(0, 2**31 - 1))
    steps = 16
    rng = np.random.default_rng(seed)
    sweep_start = draw(st.integers(5, 12))
    target_move = draw(st.integers(5, 15))
    hole_rate = draw(st.sampled_from([0.0, 0.05, 0.3]))
    carrying_from = draw(st.integers(0, 16))
    frames = []
    attention = rng.uniform(size=CFG.num_tokens).astype(np.float32)
    for t in range(steps):
        depth = scene_depth(box_at=4 if t >= target_move else 0)
        if sweep_start <= t < sweep_start + 3:
            depth[:, 4 * (t - sweep_start) : 4 * (t - sweep_start) + 4] = 0.4  # arm column
        holes = rng.uniform(size=depth.shape) < hole_rate
        depth = np.where(holes, rng.choice([0.0, np.nan, -1.0, np.inf]), depth).astype(np.float32)
        chunk = transit_chunk(CFG) if rng.uniform() < 0.5 else grasp_chunk(CFG)
        frames.append(make_frame(CFG, rng, depth, attention, chunk, carrying=t >= carrying_from))
    return frames


@given(episodes())
def test_state_transition_invariants(frames):
    state = dc.init(CFG)
    previous = None
    for frame in frames:
        reduced, new_state = jitted(CFG)(state, frame)
        check_invariants(CFG, frame, reduced, new_state)
        count = primary_count(reduced)
        if previous is not None and count > previous:
            rose = (int(new_state.restore_count) > int(state.restore_count)) or (
                int(new_state.reinit_count) > int(state.reinit_count)
            )
            assert rose, "the token count only rises on restore or re-initialization"
        if bool(frame.carrying):
            assert int(new_state.reinit_count) == int(state.reinit_count)
        previous, state = count, new_state


def _converged(cfg, attention=None):
    frames = static_episode(cfg, cfg.warmup_frames + cfg.merge_window, attention=attention)
    return run(cfg, frames)[-1][1]


def _move_patches(patches, amount):
    depth = scene_depth()
    blocks = depth.reshape(4, 4, 4, 4)
    for patch in patches:
        blocks[patch // 4, :, patch % 4, :] += amount
    return blocks.reshape(16, 16)


@pytest.mark.parametrize("extra", [0, 1])
def test_restore_fires_exactly_above_gamma(extra):
    base = small_config(reinit_threshold=1e9)  # isolate eq. (3)
    state = _converged(base)
    region = np.asarray(state.region)
    k = int(np.bincount(region[region >= 0]).argmax())
    members = np.flatnonzero(region == k)
    # γ is set to exactly m/|R_k|: moving m patches sits on the boundary (no restore, "exceeds"
    # is strict), m + 1 exceeds it.
    boundary = max(1, len(members) // 3)
    cfg = base.replace(restore_fraction=boundary / len(members))
    count = boundary + extra
    depth = _move_patches(members[:count], 0.05)
    frame = make_frame(cfg, np.random.default_rng(1), depth, attention_on(cfg, [9]))
    reduced, after = jitted(cfg)(state, frame)
    fires = extra == 1
    assert bool(after.restored[k]) == fires
    if fires:
        assert (np.asarray(after.assignment)[members] == members).all(), "region at full resolution"
        assert int(after.region_merged[k]) == 0 and int(after.region_progress[k]) == 0
    else:
        assert int(after.region_merged[k]) == int(state.region_merged[k])


def test_restored_region_restarts_once_static_again():
    cfg = small_config(reinit_threshold=1e9)
    state = _converged(cfg)
    region = np.asarray(state.region)
    k = int(np.bincount(region[region >= 0]).argmax())
    members = np.flatnonzero(region == k)
    rng = np.random.default_rng(2)
    moved = _move_patches(members, 0.05)
    reduced, state = jitted(cfg)(state, make_frame(cfg, rng, moved, attention_on(cfg, [9])))
    assert bool(state.restored[k])
    counts = []
    for _ in range(cfg.history + cfg.merge_window + 1):
        frame = make_frame(cfg, rng, moved, attention_on(cfg, [9]))
        reduced, state = jitted(cfg)(state, frame)
        counts.append(int(state.region_merged[k]))
    assert not bool(state.restored[k])
    assert counts[-1] == int(state.region_target[k]), "merging restarted and converged again"
    assert counts[: cfg.history - 1] == [0] * (cfg.history - 1), "held while the history moves"


@pytest.mark.parametrize("carrying", [False, True])
def test_reinit_when_target_moves_unless_carrying(carrying):
    attended = [8, 9]
    state = _converged(CFG, attention_on(CFG, attended))
    assert np.asarray(state.attention_protected)[attended].all()
    depth = _move_patches(attended, 0.10)
    frame = make_frame(CFG, np.random.default_rng(3), depth, attention_on(CFG, attended))
    frame = frame.replace(carrying=jnp.asarray(carrying))
    reduced, after = jitted(CFG)(state, frame)
    if carrying:
        assert int(after.phase) == MERGING and int(after.reinit_count) == 0
    else:
        assert int(after.phase) == WARMUP and int(after.reinit_count) == 1
        assert primary_count(reduced) == P, "back to full resolution"
        assert not np.asarray(after.protected).any()


def test_wrist_view_follows_the_action_chunk():
    rng = np.random.default_rng(4)
    start = CFG.view_offsets[1]
    wrist = lambda reduced: int(np.asarray(reduced.mask)[start:].sum())
    state = dc.init(CFG)
    # The first chunk's open command differs from the neutral command in force at init (0): a
    # change, so the machine holds Full-View for one call, then transit → Merge.
    reduced, state = jitted(CFG)(state, make_frame(CFG, rng, actions=transit_chunk(CFG)))
    assert int(state.aux_mode) == AUX_FULL and wrist(reduced) == 16
    reduced, state = jitted(CFG)(state, make_frame(CFG, rng, actions=transit_chunk(CFG)))
    assert int(state.aux_mode) == AUX_MERGE
    assert wrist(reduced) == 16 - int(CFG.aux_merge_ratio * 16)
    reduced, state = jitted(CFG)(state, make_frame(CFG, rng, actions=grasp_chunk(CFG)))
    assert int(state.aux_mode) == AUX_FULL and wrist(reduced) == 16


def test_vmap_equals_loop():
    batch = 3
    frames = [static_episode(CFG, 8, seed=s) for s in range(batch)]
    step = jax.jit(jax.vmap(functools.partial(dc.step, CFG)))
    states = jax.tree.map(lambda *x: jnp.stack(x), *[dc.init(CFG)] * batch)
    looped = [run(CFG, frames[b]) for b in range(batch)]
    for t in range(8):
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *[frames[b][t] for b in range(batch)])
        reduced, states = step(states, stacked)
        for b in range(batch):
            want_reduced, want_state = looped[b][t]
            chex.assert_trees_all_close(jax.tree.map(lambda x, b=b: x[b], reduced), want_reduced)
            chex.assert_trees_all_close(jax.tree.map(lambda x, b=b: x[b], states), want_state)


def test_scan_equals_loop():
    frames = static_episode(CFG, 12, seed=5)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *frames)

    def body(state, frame):
        reduced, state = dc.step(CFG, state, frame)
        return state, reduced

    final, outputs = jax.jit(lambda s, f: jax.lax.scan(body, s, f))(dc.init(CFG), stacked)
    looped = run(CFG, frames)
    for t, (reduced, _) in enumerate(looped):
        chex.assert_trees_all_close(jax.tree.map(lambda x, t=t: x[t], outputs), reduced)
    chex.assert_trees_all_close(final, looped[-1][1])


def test_compiles_once_over_20_steps():
    cfg = small_config(warmup_frames=2)  # a fresh config, so this jit cache is ours

    @jax.jit
    @chex.assert_max_traces(n=1)
    def traced_step(state, frame):
        return dc.step(cfg, state, frame)

    rng = np.random.default_rng(6)
    state = dc.init(cfg)
    for t in range(20):
        depth = _move_patches([t % 16], 0.05 * (t % 2))
        chunk = transit_chunk(cfg) if t % 3 else grasp_chunk(cfg)
        _, state = traced_step(
            state, make_frame(cfg, rng, depth, attention_on(cfg, [t % 16]), chunk)
        )
    assert int(state.frame) == 20


def test_step_keeps_state_structure_and_dtypes():
    expected = jax.eval_shape(functools.partial(dc.init, CFG))
    _, state = jitted(CFG)(dc.init(CFG), static_episode(CFG, 1)[0])
    dc.types.check_state(expected, state)


# ---- pi0.5's 16x16 grid: the stages' counts against the NumPy reference ------------------------

WIDE = wide_config(r_min=0.1)  # the hand-checked targets below use r_min = 0.1
WIDE_P = WIDE.primary.num_patches
WIDE_STEPS = WIDE.warmup_frames + WIDE.merge_window + 1


@pytest.fixture(scope="module")
def wide_run():
    """A static tabletop on the 16x16 grid with blob attention; every step's (frame, out, state)."""
    rng = np.random.default_rng(11)
    depth = wide_scene_depth()
    frames = [make_frame(WIDE, rng, depth, blob_attention(WIDE, rng)) for _ in range(WIDE_STEPS)]
    return [(frame, *out) for frame, out in zip(frames, run(WIDE, frames), strict=True)]


def _wide_reference(frames):
    grid = WIDE.primary.grid
    depth, known = ref.patch_depth(wide_scene_depth(), grid)
    edges = known & (ref.edge_strength(wide_scene_depth(), grid) > WIDE.edge_threshold)
    attention = sum(np.asarray(f.attention)[:WIDE_P] for f in frames[: WIDE.warmup_frames])
    attended = ref.attention_protected(attention)
    region, _, target = ref.partition(WIDE, depth, known, edges | attended)
    return edges, attended, region, target


def test_wide_scene_protection_and_regions_match_reference(wide_run):
    frames = [frame for frame, _, _ in wide_run]
    edges, attended, region, target = _wide_reference(frames)
    # By hand (core_helpers.wide_scene_depth): 32 patches on the wall/table border, 28 around the
    # box; the blob's μ + σ set is 29 patches, 7 of them not already edges (μ alone: 62 and 34).
    assert edges.sum() == 60 and attended.sum() == 29 and (edges | attended).sum() == 67
    state = wide_run[WIDE.warmup_frames - 1][2]
    assert int(state.phase) == MERGING
    np.testing.assert_array_equal(state.attention_protected, attended)
    np.testing.assert_array_equal(state.protected, edges | attended)
    np.testing.assert_array_equal(state.region, region)
    # 187 free patches of known depth in three regions (near table, far table, wall) and the two
    # hole patches at r_min: 51 merges at convergence.
    assert np.bincount(region[region >= 0]).tolist() == [81, 74, 32, 2]
    assert target.tolist() == [8, 21, 22, 0]
    np.testing.assert_array_equal(state.region_target, target)


def test_wide_scene_merges_follow_eq2(wide_run):
    frames = [frame for frame, _, _ in wide_run]
    target = _wide_reference(frames)[3]
    counts = []
    for t in range(1, WIDE_STEPS - WIDE.warmup_frames + 1):
        frame, reduced, state = wide_run[WIDE.warmup_frames - 1 + t]
        merges = ref.scheduled(target, t, WIDE.merge_window)
        np.testing.assert_array_equal(state.region_merged, merges, err_msg=f"frame t0+{t}")
        counts.append(primary_count(reduced, WIDE))
        check_invariants(WIDE, frame, reduced, state)
    # ⌊p·m_k/5⌋ summed over the regions for p = 1 .. 5, then held.
    assert counts == [256 - 9, 256 - 19, 256 - 29, 256 - 39, 256 - 51, 256 - 51]
    assert int(wide_run[-1][1].num_tokens) == 256 - 51 + 256, "wrist at full view"


# ---- ablation switches: each removes exactly its mechanism ---------------------------------------


def test_no_partition_uses_one_region():
    cfg = dc.ablation("no_partition", CFG)
    state = _converged(cfg)
    region = np.asarray(state.region)
    assert set(region[region >= 0].tolist()) == {0}
    assert int(state.region_merged[0]) == int(cfg.uniform_ratio * (region >= 0).sum() + 1e-4)


def test_no_protection_merges_attended_and_edge_patches():
    cfg = dc.ablation("no_protection", CFG)
    state = _converged(cfg, attention_on(cfg, [0, 1]))
    assert not np.asarray(state.protected).any()
    assert np.asarray(state.attention_protected)[[0, 1]].all(), "P_att still drives eq. (4)"
    depth, known = ref.patch_depth(scene_depth(), CFG.primary.grid)
    want_region, _, want_target = ref.partition(cfg, depth, known, np.zeros(P, bool))
    np.testing.assert_array_equal(state.region, want_region)
    np.testing.assert_array_equal(state.region_merged, want_target)
    # The wall row (patches 0-3) is all P_edge in the full run, and 0, 1 are P_att. Here it is the
    # far region and merges ⌊0.7·4⌋ = 2 tokens: its bipartite sources are patches 0 and 2, so both
    # merge into a destination (1 or 3).
    assert np.flatnonzero(want_region == 2).tolist() == [0, 1, 2, 3]
    assert want_target[2] == 2
    assignment = np.asarray(state.assignment)
    assert assignment[0] in (1, 3) and assignment[2] in (1, 3), assignment[:4]
    assert len(np.unique(assignment)) == P - want_target.sum()


def test_no_progressive_merges_in_one_shot():
    cfg = dc.ablation("no_progressive", CFG)
    results = run(cfg, static_episode(cfg, cfg.warmup_frames + 1))
    state = results[-1][1]
    np.testing.assert_array_equal(state.region_merged, state.region_target)


def test_no_reinit_ignores_target_motion():
    cfg = dc.ablation("no_reinit", CFG)
    state = _converged(cfg, attention_on(cfg, [8, 9]))
    frame = make_frame(
        cfg, np.random.default_rng(7), _move_patches([8, 9], 0.1), attention_on(cfg, [8, 9])
    )
    _, after = jitted(cfg)(state, frame)
    assert int(after.phase) == MERGING and int(after.reinit_count) == 0


def test_no_restore_keeps_moving_regions_merged():
    cfg = small_config(use_restore=False, reinit_threshold=1e9)
    state = _converged(cfg)
    moved = _move_patches(range(16), 0.05)
    _, after = jitted(cfg)(state, make_frame(cfg, np.random.default_rng(8), moved))
    assert not np.asarray(after.restored).any()
    np.testing.assert_array_equal(after.region_merged, state.region_merged)


def test_no_aux_passes_the_wrist_view():
    cfg = dc.ablation("no_aux", CFG)
    frame = make_frame(cfg, np.random.default_rng(9), actions=transit_chunk(cfg))
    reduced, state = jitted(cfg)(dc.init(cfg), frame)
    reduced, state = jitted(cfg)(state, frame)
    assert int(state.aux_mode) == AUX_FULL
    assert int(np.asarray(reduced.mask)[cfg.view_offsets[1] :].sum()) == 16


# ---- bad input --------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf])
def test_sensor_holes_never_poison_the_state(bad):
    """Holes appearing and vanishing in a static scene: finite tokens, no restore, no re-init."""
    rng = np.random.default_rng(10)
    state = dc.init(CFG)
    for t in range(CFG.warmup_frames + CFG.merge_window + 6):
        depth = scene_depth()
        holes = rng.uniform(size=depth.shape) < (0.3 if t % 2 else 0.0)
        depth = np.where(holes, bad, depth).astype(np.float32)
        frame = make_frame(CFG, rng, depth, attention_on(CFG, [9, 10]))
        reduced, state = jitted(CFG)(state, frame)
        assert np.isfinite(np.asarray(reduced.tokens)).all()
        check_invariants(CFG, frame, reduced, state)
    assert int(state.restore_count) == 0 and int(state.reinit_count) == 0
    assert int(state.phase) == MERGING


def test_all_invalid_and_constant_depth_are_defined():
    for depth in (np.zeros((16, 16), np.float32), np.full((16, 16), 1.5, np.float32)):
        state = dc.init(CFG)
        for frame in static_episode(CFG, CFG.warmup_frames + 3, depth=depth):
            reduced, state = jitted(CFG)(state, frame)
            assert np.isfinite(np.asarray(reduced.tokens)).all()
            assert np.isfinite(np.asarray(state.region_ratio)).all()
        assert int(state.restore_count) == 0 and int(state.reinit_count) == 0


def _with(frame, **changes):
    return frame.replace(**changes)


@pytest.mark.parametrize(
    ("change", "field", "expected", "actual"),
    [
        (
            lambda f: _with(f, tokens=(f.tokens[0][:15], f.tokens[1])),
            "frame.tokens[0]",
            "(16, 8)",
            "(15, 8)",
        ),
        (lambda f: _with(f, depth=(f.depth[0][:8], None)), "frame.depth[0]", "(16, 16)", "(8, 16)"),
        (lambda f: _with(f, attention=f.attention[:5]), "frame.attention", "(32,)", "(5,)"),
        (lambda f: _with(f, actions=f.actions[:, :3]), "frame.actions", "(H_a, >=7)", "(4, 3)"),
        (lambda f: _with(f, carrying=jnp.zeros(3, bool)), "frame.carrying", "()", "(3,)"),
        (lambda f: _with(f, carrying=jnp.asarray(1)), "frame.carrying", "bool", "int32"),
        (
            lambda f: _with(f, tokens=(f.tokens[0].astype(jnp.int32), f.tokens[1])),
            "frame.tokens[0]",
            "float",
            "int32",
        ),
    ],
)
def test_bad_shapes_fail_at_trace_time_naming_the_field(change, field, expected, actual):
    frame = change(static_episode(CFG, 1)[0])
    with pytest.raises(ValueError) as error:
        jax.eval_shape(functools.partial(dc.step, CFG), dc.init(CFG), frame)
    message = str(error.value)
    assert field in message and expected in message and actual in message, message


def _cast(state, field, dtype):
    return state.replace(**{field: getattr(state, field).astype(dtype)})


@pytest.mark.parametrize(
    ("make_state", "field", "expected", "actual"),
    [
        # A state of another grid (2x2 primary: 4 patches instead of 16).
        (
            lambda: dc.init(
                CFG.replace(views=(dataclasses.replace(CFG.views[0], grid=(2, 2)), CFG.views[1]))
            ),
            "state.attention_sum",
            "(16,)",
            "(4,)",
        ),
        (lambda: dc.init(CFG.replace(num_regions=2)), "state.region_depth", "(4,)", "(3,)"),
        (lambda: dc.init(CFG.replace(history_len=3)), "state.depth_history", "(5, 16)", "(3, 16)"),
        (
            lambda: _cast(dc.init(CFG), "aux_gripper", jnp.float16),
            "state.aux_gripper",
            "float32",
            "float16",
        ),
        (lambda: _cast(dc.init(CFG), "phase", jnp.float32), "state.phase", "int32", "float32"),
        (
            lambda: jax.tree.map(lambda x: jnp.stack([x, x]), dc.init(CFG)),
            "state.phase",
            "()",
            "(2,)",
        ),
        (lambda: compressors.get("identity").init(), "state", "CacheState", "CounterState"),
    ],
)
def test_foreign_state_fails_at_trace_time_naming_the_field(make_state, field, expected, actual):
    frame = static_episode(CFG, 1)[0]
    with pytest.raises(ValueError) as error:
        jax.eval_shape(functools.partial(dc.step, CFG), make_state(), frame)
    message = str(error.value)
    assert message.startswith(field) and expected in message and actual in message, message


# ---- non-finite tokens (depthcache_jax.sanitize) ----------------------------------------------------


@pytest.mark.parametrize("which", ["member", "representative"])
def test_a_nonfinite_token_is_never_merged_and_leaves_no_trace(which):
    """Converged (no merges left to add), wrist in Merge: one NaN entry in a merged primary patch
    and an inf wrist token. The NaN patch leaves its group for this frame (its own token, holding
    the mean of the view's finite tokens), the rest of the group is the mean of its finite members,
    the wrist stays merged, and the next state is the clean run's but for the counter."""
    steps = CFG.warmup_frames + CFG.merge_window + 1
    frames = static_episode(CFG, steps, actions=transit_chunk(CFG))
    clean = run(CFG, frames)
    reduced, state = clean[-1]
    before = clean[-2][1]
    assignment = np.asarray(before.assignment)
    np.testing.assert_array_equal(state.assignment, assignment)  # converged
    sizes = np.bincount(assignment, minlength=P)
    rep = int(np.flatnonzero(sizes >= 2)[0])
    members = np.flatnonzero(assignment == rep)
    bad = rep if which == "representative" else int(members[members != rep][0])
    tokens = [np.array(t) for t in frames[-1].tokens]
    tokens[0][bad, 3] = np.nan
    tokens[1][5, :] = np.inf
    broken = frames[-1].replace(tokens=tuple(jnp.asarray(t) for t in tokens))
    out, after = jitted(CFG)(before, broken)

    assert int(out.num_nonfinite) == 2 and int(after.nonfinite_count) == 2
    assert np.isfinite(np.asarray(out.tokens)).all()
    assert int(out.num_tokens) == int(reduced.num_tokens) + 1  # only the NaN patch split out
    out_assignment, out_sizes = np.asarray(out.assignment), np.asarray(out.sizes)
    finite = np.delete(tokens[0], bad, axis=0)
    assert out_assignment[bad] == bad and out_sizes[bad] == 1
    np.testing.assert_allclose(out.tokens[bad], finite.mean(0), rtol=1e-5, atol=1e-6)
    rest = members[members != bad]
    slot = int(out_assignment[rest[0]])
    assert slot == (rep if which == "member" else rest.min())
    np.testing.assert_array_equal(out_assignment[rest], slot)
    np.testing.assert_allclose(out.tokens[slot], tokens[0][rest].mean(0), rtol=1e-5, atol=1e-6)
    # Wrist: still the Merge state's count; the inf token is its own token.
    wrist = slice(CFG.view_offsets[1], None)
    assert int(after.aux_mode) == AUX_MERGE
    assert int(np.asarray(out.mask)[wrist].sum()) == int(np.asarray(reduced.mask)[wrist].sum())
    assert out_assignment[CFG.view_offsets[1] + 5] == CFG.view_offsets[1] + 5
    # No trace in the carried state but this frame's wrist topology (`aux_protect` carries it as
    # it was output, view-local, for the next frame's attention).
    np.testing.assert_array_equal(after.aux_assignment, out_assignment[wrist] - CFG.view_offsets[1])
    chex.assert_trees_all_equal(
        after.replace(nonfinite_count=state.nonfinite_count, aux_assignment=state.aux_assignment),
        state,
    )


# ---- robot self-filtering (Frame.robot; docs/paper-gaps.md) ----------------------------------------


def _arm_over(patches, depth_m=0.6):
    """Depth with an 'arm' at ``depth_m`` over whole ``patches``, and its per-pixel mask."""
    depth = scene_depth()
    mask = np.zeros(depth.shape, bool)
    blocks, masks = depth.reshape(4, 4, 4, 4), mask.reshape(4, 4, 4, 4)
    for patch in patches:
        blocks[patch // 4, :, patch % 4, :] = depth_m
        masks[patch // 4, :, patch % 4, :] = True
    return blocks.reshape(16, 16), masks.reshape(16, 16)


@pytest.mark.parametrize("masked", [False, True])
def test_the_arm_over_attended_patches_reinitializes_only_without_the_mask(masked):
    attended = [8, 9]
    state = _converged(CFG, attention_on(CFG, attended))
    depth, mask = _arm_over([8])  # 0.9 m table patch → 0.6 m arm: eq. (4) score 0.15 > 0.02
    frame = make_frame(CFG, np.random.default_rng(3), depth, attention_on(CFG, attended))
    frame = frame.replace(robot=jnp.asarray(mask) if masked else None)
    reduced, after = jitted(CFG)(state, frame)
    assert int(after.reinit_count) == (0 if masked else 1)
    assert int(after.phase) == (MERGING if masked else WARMUP)
    expected_score = 0.0 if masked else abs(0.6 - float(state.init_depth[8])) / 2
    np.testing.assert_allclose(float(after.reinit_score), expected_score, atol=1e-5)


@pytest.mark.parametrize("masked", [False, True])
def test_the_arm_over_a_region_restores_it_only_without_the_mask(masked):
    cfg = small_config(reinit_threshold=1e9, restore_fraction=0.2)  # isolate eq. (3)
    state = _converged(cfg)
    region = np.asarray(state.region)
    k = int(np.bincount(region[region >= 0]).argmax())
    members = np.flatnonzero(region == k)
    depth, mask = _arm_over(members[: len(members) // 2 + 1])
    frame = make_frame(cfg, np.random.default_rng(1), depth, attention_on(cfg, [9]))
    frame = frame.replace(robot=jnp.asarray(mask) if masked else None)
    _, after = jitted(cfg)(state, frame)
    assert bool(after.restored[k]) != masked
    # The arm's depth never enters the history: once it leaves, nothing has moved.
    rng = np.random.default_rng(2)
    for _ in range(cfg.history):
        _, after = jitted(cfg)(after, make_frame(cfg, rng, attention=attention_on(cfg, [9])))
    if masked:
        assert int(after.restore_count) == 0


@pytest.mark.parametrize("split", [False, True])
def test_patches_under_the_arm_leave_their_groups_with_robot_split(split):
    cfg = small_config(reinit_threshold=1e9, robot_split=split)
    state = _converged(cfg)
    assignment = np.asarray(state.assignment)
    merged = np.flatnonzero(np.bincount(assignment, minlength=P) > 1)
    group = np.flatnonzero(assignment == merged[0])  # a merged group of the topology
    covered = int(group[0])
    _, mask = _arm_over([covered])
    frame = make_frame(cfg, np.random.default_rng(5), attention=attention_on(cfg, [9]))
    frame = frame.replace(robot=jnp.asarray(mask))
    reduced, after = jitted(cfg)(state, frame)
    out = np.asarray(reduced.assignment)[:P]
    alone = out[covered] == covered and (out == covered).sum() == 1
    assert alone == split
    check_invariants(cfg, frame, reduced, after)
    # The carried topology keeps the patch in its group: the next clean frame merges it again.
    frame = make_frame(cfg, np.random.default_rng(6), attention=attention_on(cfg, [9]))
    reduced, _ = jitted(cfg)(after, frame)
    np.testing.assert_array_equal(np.asarray(reduced.assignment)[:P], assignment)


def test_the_arm_stays_out_of_kmeans_and_edges_at_initialization():
    cfg = small_config()
    depth, mask = _arm_over([5, 6])
    rng = np.random.default_rng(7)
    frames = [
        make_frame(cfg, rng, depth, attention_on(cfg, [9])).replace(robot=jnp.asarray(mask))
        for _ in range(cfg.warmup_frames)
    ]
    state = run(cfg, frames)[-1][1]
    region = np.asarray(state.region)
    assert (region[[5, 6]] == cfg.num_regions).all(), "unknown-depth slot, at r_min"
    assert not np.asarray(state.init_valid)[[5, 6]].any()


def test_no_mask_and_an_empty_mask_are_bit_identical():
    cfg = small_config()
    frames = static_episode(cfg, cfg.warmup_frames + cfg.merge_window + 2)
    empty = [f.replace(robot=jnp.zeros((P,), bool)) for f in frames]
    for (a, sa), (b, sb) in zip(run(cfg, frames), run(cfg, empty), strict=True):
        jax.tree.map(np.testing.assert_array_equal, (a, sa), (b, sb))


def test_robot_filter_off_ignores_the_mask():
    cfg = small_config(robot_filter=False)
    attended = [8, 9]
    state = _converged(cfg, attention_on(cfg, attended))
    depth, mask = _arm_over([8])
    frame = make_frame(cfg, np.random.default_rng(3), depth, attention_on(cfg, attended))
    _, plain = jitted(cfg)(state, frame)
    _, masked = jitted(cfg)(state, frame.replace(robot=jnp.asarray(mask)))
    jax.tree.map(np.testing.assert_array_equal, plain, masked)


def test_a_robot_mask_of_the_wrong_shape_names_the_field():
    frame = make_frame(CFG, np.random.default_rng(0)).replace(robot=jnp.zeros((3, 3), bool))
    with pytest.raises(ValueError, match=r"frame\.robot: expected shape"):
        jitted(CFG)(dc.init(CFG), frame)


def test_restore_scope_moving_splits_out_only_the_moving_patches():
    cfg = small_config(reinit_threshold=1e9, restore_fraction=0.2, restore_scope="moving")
    state = _converged(cfg)
    region = np.asarray(state.region)
    k = int(np.bincount(region[region >= 0]).argmax())
    members = np.flatnonzero(region == k)
    moved = members[: len(members) // 2 + 1]  # above γ: the "region" scope would restore R_k
    frame = make_frame(cfg, np.random.default_rng(1), _move_patches(moved, 0.05))
    frame = frame.replace(attention=jnp.asarray(attention_on(cfg, [9])))
    reduced, after = jitted(cfg)(state, frame)
    assert not np.asarray(after.restored).any() and int(after.restore_count) == 0
    # Reference: the converged topology with the moving patches taken out (a group whose
    # representative moved is represented by its lowest remaining member); nothing else changes.
    expected = np.asarray(state.assignment).copy()
    excluded = np.isin(np.arange(P), moved)
    for rep in np.unique(expected):
        group = np.flatnonzero(np.asarray(state.assignment) == rep)
        rest = group[~excluded[group]]
        if rest.size:
            expected[rest] = rep if not excluded[rep] else rest.min()
    expected[excluded] = np.flatnonzero(excluded)
    np.testing.assert_array_equal(np.asarray(reduced.assignment)[:P], expected)
    check_invariants(cfg, frame, reduced, after)


# ---- aux_protect (the wrist's attended patches; docs/paper-gaps.md) --------------------------------


def test_aux_protect_reads_the_next_frames_attention_through_the_carried_wrist_topology():
    """Frame 1 merges the wrist and carries its topology; frame 2's attention, in frame 1's slots
    (as `model_call` maps it back), falls on one merged group: under ``jit`` and ``vmap`` every
    patch of that group is its own token on frame 2, and the Merge count is unchanged. (Frame 0
    is Full-View: the gripper command in force before it is unknown, 0, so the chunk "changes" it.)"""
    cfg = CFG.replace(aux_protect=True)
    frames = static_episode(cfg, 3, actions=transit_chunk(cfg))
    _, (out1, state1) = run(cfg, frames[:2])
    start = cfg.view_offsets[1]
    wrist1 = np.asarray(out1.assignment)[start:] - start
    np.testing.assert_array_equal(state1.aux_assignment, wrist1)
    sizes = np.bincount(wrist1, minlength=P)
    rep = int(np.flatnonzero(sizes >= 2)[0])
    attention = np.zeros(cfg.num_tokens, np.float32)
    attention[start + np.flatnonzero(sizes)] = 0.01  # every token of frame 1 got a little
    attention[start + rep] = 1.0  # and one merged token most of it
    frame2 = frames[2].replace(attention=jnp.asarray(attention))
    out2, _ = jitted(cfg)(state1, frame2)
    wrist2 = np.asarray(out2.assignment)[start:] - start
    for patch in np.flatnonzero(wrist1 == rep):
        assert wrist2[patch] == patch and (wrist2 == patch).sum() == 1, f"patch {patch} merged"
    kept = lambda out: int(np.asarray(out.mask)[start:].sum())
    assert kept(out2) == kept(out1) == P - int(cfg.aux_merge_ratio * P)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), (state1, frame2))
    out_b, _ = jax.jit(jax.vmap(functools.partial(dc.step, cfg)))(*batch)
    np.testing.assert_array_equal(np.asarray(out_b.assignment)[1], np.asarray(out2.assignment))


# ---- aux_reuse (issue 36: a Merge frame without a fresh matching) ----------------------------------


def _wrist(out, cfg):
    start = cfg.view_offsets[1]
    return np.asarray(out.assignment)[start:] - start


def test_aux_reuse_keeps_the_wrist_topology_for_that_many_merge_frames_then_matches_afresh():
    """Frames 1..5 are Merge (frame 0 Full-View: the command in force changes). With aux_reuse = 2,
    frames 2 and 3 take frame 1's topology, frame 4 matches afresh and frame 5 reuses it; each
    reused frame's wrist tokens are this frame's group means (a NumPy reference); under ``scan``
    the whole episode compiles once and gives the per-step results."""
    cfg = CFG.replace(aux_reuse=2)
    frames = static_episode(cfg, 6, actions=transit_chunk(cfg), seed=4)
    rows = run(cfg, frames)
    exact = run(CFG, frames)  # the default: matched every frame
    wrist = [_wrist(out, cfg) for out, _ in rows]
    assert [int(state.aux_age) for _, state in rows] == [0, 0, 1, 2, 0, 1]
    np.testing.assert_array_equal(wrist[2], wrist[1])
    np.testing.assert_array_equal(wrist[3], wrist[1])
    np.testing.assert_array_equal(wrist[5], wrist[4])
    for t in (1, 4):  # a matching frame is the exact step's
        np.testing.assert_array_equal(wrist[t], _wrist(exact[t][0], CFG))
    assert not np.array_equal(wrist[2], _wrist(exact[2][0], CFG)), "frame 2 would match otherwise"
    start = cfg.view_offsets[1]
    tokens = np.asarray(frames[3].tokens[1])
    out = rows[3][0]
    for rep in np.unique(wrist[3]):
        want = tokens[wrist[3] == rep].mean(0)
        np.testing.assert_allclose(out.tokens[start + rep], want, rtol=1e-5, atol=1e-6)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *frames)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def scan(state, frames):
        return jax.lax.scan(lambda s, f: dc.step(cfg, s, f)[::-1], state, frames)

    _, outs = scan(dc.init(cfg), stacked)
    for t in range(6):
        np.testing.assert_array_equal(
            np.asarray(outs.assignment)[t], np.asarray(rows[t][0].assignment)
        )


def test_aux_reuse_splits_a_nonfinite_token_out_of_its_reused_group():
    cfg = CFG.replace(aux_reuse=3)
    frames = static_episode(cfg, 3, actions=transit_chunk(cfg), seed=4)
    rows = run(cfg, frames[:2])
    wrist1 = _wrist(rows[1][0], cfg)
    member = int(np.flatnonzero(wrist1 != np.arange(P))[0])  # a merged, non-representative patch
    tokens = list(frames[2].tokens)
    tokens[1] = tokens[1].at[member, 0].set(jnp.nan)
    out, state = jitted(cfg)(rows[1][1], frames[2].replace(tokens=tuple(tokens)))
    wrist2 = _wrist(out, cfg)
    assert int(state.aux_age) == 1 and wrist2[member] == member
    others = np.arange(P) != member
    np.testing.assert_array_equal(wrist2[others], wrist1[others])
    assert np.isfinite(np.asarray(out.tokens)).all() and int(out.num_nonfinite) == 1
