"""Issue 36's cheap steady frames change no bit: the live `step` against a frozen copy of the step
before the restructuring (tests/frozen_step, the package's step path at f281ae6).

Outputs (`Reduced`) and states are compared bit for bit (float leaves as their integer bits, so
even the sign of a zero counts) over episodes that hold every kind of frame: warmup, the
initialization, the ramp of eq. (2), steady frames with the wrist in Full-View and in Merge, eq. (3)
restores, eq. (4) re-initializations, non-finite tokens (NaN and inf, one view or both, during
warmup, ramp and steady frames), sensor holes, and the robot mask (`Frame.robot`, per pixel and per
patch). Under ``jit`` per step, ``vmap`` over robots at different phases and ``lax.scan`` over an
episode, with one compile; and once more with every `branch.cond` as a select, which is what a GPU
runs.
"""

import dataclasses
import functools

import chex
import frozen_step.cache as frozen
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from core_helpers import (
    attention_on,
    grasp_chunk,
    make_frame,
    scene_depth,
    small_config,
    transit_chunk,
    wide_config,
)
from hypothesis import given
from hypothesis import strategies as st

import depthcache_jax as dc
from depthcache_jax import branch, synthetic
from depthcache_jax.depth import robot_patches
from depthcache_jax.types import AUX_MERGE, MERGING, WARMUP

#: The frozen step predates `aux_protect` (issue 35), so the comparison runs with it off: what it
#: checks is that the restructuring changed no bit, not the wrist's protection.
WIDE = wide_config(aux_protect=False)
#: The configs the comparison runs on: the defaults, one-shot merging (two rounds a frame, the
#: second often with nothing left to do), restore of the moving patches only, and no robot split.
CONFIGS = {
    "default": WIDE,
    "no_progressive": WIDE.replace(use_progressive=False),
    "restore_moving": WIDE.replace(restore_scope="moving"),
    "no_robot_split": WIDE.replace(robot_split=False),
}
STEPS = 60


def bits(tree):
    """Every leaf as an integer array of its raw bits (floats: -0.0 and +0.0 differ)."""

    def leaf_bits(x):
        x = np.asarray(x)
        if x.dtype.kind == "f" or x.dtype.name == "bfloat16":
            return x.view(f"u{x.dtype.itemsize}")
        return x

    return jax.tree.map(leaf_bits, tree)


def assert_bit_identical(got, want, what=""):
    got_leaves, got_def = jax.tree_util.tree_flatten_with_path(bits(got))
    want_leaves, want_def = jax.tree_util.tree_flatten(bits(want))
    assert got_def == want_def, what
    for (path, got_leaf), want_leaf in zip(got_leaves, want_leaves, strict=True):
        assert got_leaf.shape == want_leaf.shape, f"{what}{jax.tree_util.keystr(path)}"
        np.testing.assert_array_equal(
            got_leaf, want_leaf, err_msg=f"{what}{jax.tree_util.keystr(path)} differs"
        )


#: State fields the frozen step predates: the wrist's carried topology and its age (`aux_protect`,
#: issue 35; `aux_reuse`, issue 36) and the token credit (`rho_floor`, issue 35).
NEW_FIELDS = ("aux_assignment", "aux_age", "token_credit")


def frozen_fields(state) -> dict:
    """A state's fields that the frozen step also has, by name."""
    names = [f.name for f in dataclasses.fields(state) if f.name not in NEW_FIELDS]
    return {name: getattr(state, name) for name in names}


def _poison(frame, t):
    """Non-finite tokens on some frames: NaN in the primary, inf in the wrist, both at once."""
    tokens = list(frame.tokens)
    if t in (2, 7, 20, 33, 47):
        tokens[0] = tokens[0].at[(5 * t) % 256, t % 8].set(jnp.nan)
    if t in (7, 16, 25, 40):
        tokens[1] = tokens[1].at[(3 * t) % 256].set(jnp.inf)
    if t == 27:  # a whole row of patches at once
        tokens[0] = tokens[0].at[16:32, 0].set(-jnp.inf)
    return frame.replace(tokens=tuple(tokens))


def _robot(scene, cfg, t, per_patch):
    """The synthetic arm's pixels (or patches) as `Frame.robot`; the mask misses the arm on
    frames 16-21, so the arm's sweep still restores a region there."""
    _, label = synthetic.primary_scene(scene, synthetic.image_shape(cfg.primary), t)
    robot = (label == synthetic.ARM) & (not 16 <= t < 22)
    return robot_patches(robot, cfg.primary.grid, cfg.robot_patch_fraction) if per_patch else robot


@functools.cache
def episode(robot: str = "none", seed: int = 0) -> list:
    """A synthetic 60-step episode on the 16x16 layout with holes, non-finite tokens and, with
    ``robot`` ``"pixel"`` or ``"patch"``, the arm's mask on every frame."""
    scene = synthetic.SceneConfig(hole_patches=0.03, hole_pixels=0.01)
    frames = synthetic.make_episode(WIDE, jax.random.key(seed), STEPS, scene)
    out = []
    for t in range(STEPS):
        frame = _poison(jax.tree.map(lambda leaf, t=t: leaf[t], frames), t)
        if robot != "none":
            frame = frame.replace(robot=_robot(scene, WIDE, t, robot == "patch"))
        out.append(frame)
    return out


@functools.cache
def jitted(module_step, cfg):
    return jax.jit(functools.partial(module_step, cfg))


def run_both(cfg, frames):
    """``[(live reduced, live state, frozen reduced, frozen state, state before)]`` per frame."""
    live, old = dc.init(cfg), frozen.init(cfg)
    assert_bit_identical(frozen_fields(live), frozen_fields(old), "init ")
    rows = []
    for frame in frames:
        before = live
        live_out, live = jitted(dc.step, cfg)(live, frame)
        old_out, old = jitted(frozen.step, cfg)(old, frame)
        rows.append((live_out, live, old_out, old, before))
    return rows


def kinds_of(rows) -> set[str]:
    kinds = set()
    for out, after, _, _, before in rows:
        if int(before.phase) == WARMUP:
            kinds.add("init" if int(after.phase) == MERGING else "warmup")
        elif int(after.reinit_count) > int(before.reinit_count):
            kinds.add("reinit")
        elif int(after.restore_count) > int(before.restore_count):
            kinds.add("restore")
        elif (np.asarray(after.region_merged) != np.asarray(before.region_merged)).any():
            kinds.add("ramp")
        else:
            wrist = "merge" if int(after.aux_mode) == AUX_MERGE else "full"
            kinds.add(f"steady, wrist {wrist}")
        if int(out.num_nonfinite):
            kinds.add("nonfinite")
    return kinds


@pytest.mark.parametrize("robot", ["none", "pixel", "patch"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_frame_is_bit_identical_to_the_frozen_step(name, robot):
    if robot != "none" and name not in ("default", "no_robot_split"):
        pytest.skip("the robot mask is compared on the configs that use it differently")
    cfg = CONFIGS[name]
    rows = run_both(cfg, episode(robot))
    for t, (live_out, live, old_out, old, _) in enumerate(rows):
        assert_bit_identical(live_out, old_out, f"{name}/{robot} t={t} reduced")
        assert_bit_identical(frozen_fields(live), frozen_fields(old), f"{name}/{robot} t={t} state")
    kinds = kinds_of(rows)
    wanted = {"warmup", "init", "ramp", "reinit", "nonfinite"}
    wanted |= {"steady, wrist full", "steady, wrist merge"}
    if cfg.restore_scope == "region":  # "moving" splits the moving patches out, never restores
        wanted.add("restore")
    assert wanted <= kinds, f"the episode misses {wanted - kinds}"


def test_vmap_over_robots_at_different_phases_is_bit_identical():
    cfg, batch = WIDE, 3
    frames = episode("patch")
    stack = lambda items: jax.tree.map(lambda *x: jnp.stack(x), *items)
    live_step = jax.jit(jax.vmap(functools.partial(dc.step, cfg)))
    old_step = jax.jit(jax.vmap(functools.partial(frozen.step, cfg)))
    live = old = stack([dc.init(cfg)] * batch)
    for t in range(STEPS):
        frame = stack([frames[(t + 17 * b) % STEPS] for b in range(batch)])
        live_out, live = live_step(live, frame)
        old_out, old = old_step(old, frame)
        assert_bit_identical(live_out, old_out, f"vmap t={t} reduced")
        assert_bit_identical(frozen_fields(live), frozen_fields(old), f"vmap t={t} state")


def test_scan_over_an_episode_is_bit_identical_and_compiles_once():
    cfg = WIDE
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *episode("pixel"))

    def scan(module_step):
        body = lambda state, frame: module_step(cfg, state, frame)[::-1]
        return jax.jit(lambda s, f: jax.lax.scan(body, s, f))(dc.init(cfg), stacked)

    live_state, live_out = scan(dc.step)
    old_state, old_out = scan(frozen.step)
    assert_bit_identical(live_out, old_out, "scan reduced ")
    assert_bit_identical(frozen_fields(live_state), frozen_fields(old_state), "scan state ")


def test_one_compile_over_every_kind_of_frame():
    cfg = WIDE.replace(warmup_frames=4)  # a fresh config: this jit cache is ours

    @jax.jit
    @chex.assert_max_traces(n=1)
    def traced_step(state, frame):
        return dc.step(cfg, state, frame)

    state = dc.init(cfg)
    for frame in episode("patch"):
        _, state = traced_step(state, frame)
    assert int(state.frame) == STEPS and int(state.reinit_count) >= 1


def test_the_select_path_of_accelerators_is_bit_identical(monkeypatch):
    """Every `branch.cond` as a select (what a GPU runs at batch 1), against the frozen step."""
    select = lambda pred, true_fn, false_fn, *ops: branch.select_tree(
        pred, true_fn(*ops), false_fn(*ops)
    )
    monkeypatch.setattr(branch, "cond", select)
    cfg = WIDE.replace(warmup_frames=3)  # a fresh config: traced under the patch
    rows = run_both(cfg, episode("patch"))
    for t, (live_out, live, old_out, old, _) in enumerate(rows):
        assert_bit_identical(live_out, old_out, f"select t={t} reduced")
        assert_bit_identical(frozen_fields(live), frozen_fields(old), f"select t={t} state")


# ---- random episodes on the 4x4 layout -----------------------------------------------------------

SMALL = small_config(warmup_frames=2, merge_window=2)


@st.composite
def small_episodes(draw):
    """Random frames: moved patches, holes, non-finite tokens, robot patches, chunks, carrying."""
    seed = draw(st.integers(0, 2**16))
    length = draw(st.integers(6, 16))
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(length):
        depth = scene_depth(shift=float(rng.choice([0.0, 0.0, 0.05])))
        holes = rng.uniform(size=depth.shape) < rng.choice([0.0, 0.1])
        depth = np.where(holes, 0.0, depth).astype(np.float32)
        chunk = transit_chunk(SMALL) if rng.uniform() < 0.6 else grasp_chunk(SMALL)
        attention = attention_on(SMALL, rng.choice(16, size=2, replace=False))
        frame = make_frame(SMALL, rng, depth, attention, chunk, carrying=rng.uniform() < 0.2)
        tokens = list(frame.tokens)
        for view in range(2):
            if rng.uniform() < 0.25:
                row, value = rng.integers(16), rng.choice([np.nan, np.inf, -np.inf])
                tokens[view] = tokens[view].at[row, rng.integers(8)].set(value)
        robot = jnp.asarray(rng.uniform(size=16) < rng.choice([0.0, 0.2]))
        frames.append(frame.replace(tokens=tuple(tokens), robot=robot))
    return frames


@given(small_episodes())
def test_random_small_episodes_are_bit_identical(frames):
    for t, (live_out, live, old_out, old, _) in enumerate(run_both(SMALL, frames)):
        assert_bit_identical(live_out, old_out, f"t={t} reduced")
        assert_bit_identical(frozen_fields(live), frozen_fields(old), f"t={t} state")


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_the_fill_is_the_live_sanitize_replacement_as_reduce_views_emits_it(dtype):
    """`cache._fill_value` restates `sanitize.sanitize_tokens`' replacement: the two agree bit for
    bit, so a change there cannot slip past the frozen comparison unnoticed."""
    from depthcache_jax.cache import _fill_value
    from depthcache_jax.matching import reduce_views
    from depthcache_jax.sanitize import nonfinite_tokens, sanitize_tokens

    rng = np.random.default_rng(7)
    for bad_rows in ([3], [0, 5, 9], list(range(12))):
        tokens = rng.normal(size=(12, 16)).astype(np.float32)
        tokens[bad_rows, 1] = np.nan
        tokens[bad_rows[:1], 2] = np.inf
        tokens = jnp.asarray(tokens, dtype)
        clean, bad = sanitize_tokens(tokens)
        want = reduce_views((clean,), (jnp.arange(12, dtype=jnp.int32),)).tokens[bad_rows[0]]
        got = jax.jit(_fill_value)(tokens, nonfinite_tokens(tokens)).astype(dtype)
        assert_bit_identical(got, want, f"{dtype.__name__} rows {bad_rows} ")
