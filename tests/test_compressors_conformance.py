"""The conformance suite every registered compressor passes (CONVENTIONS §8).

Parametrized over `compressors.names()` on a small two-camera layout (4x4 patches of width 16,
16x16 depth): jit, vmap vs a loop, scan vs a loop, compiles once, state structure and dtypes
unchanged by a step, finite outputs on bad depth, `compact` never drops a valid token, and the
`Reduced` invariants of the compressor's kind:

* every kind: positions = arange, num_tokens = mask.sum(), invalid slots hold zero tokens and size 0,
  a valid slot is its own representative;
* ``merge`` and ``model``: every patch is assigned to a valid slot of its own view, the valid sizes of
  a view sum to its patch count, and every valid token is the mean of the frame's patch tokens
  assigned to it;
* ``drop``: a kept patch is its own token (size 1, unchanged), a dropped one has assignment -1.
"""

from __future__ import annotations

import dataclasses
import functools

import fakes
import jax
import numpy as np
import pytest

from depthcache_jax import compressors
from depthcache_jax.compact import compact
from depthcache_jax.types import check_state

NAMES = compressors.names()
VIEWS = fakes.small_views()
NUM = sum(v.num_patches for v in VIEWS)
EPISODE = 8
# Test-only: the suite checks semantics on tiny shapes, where XLA:CPU's optimisation passes cost
# ~3x the compile time (4.2 s → 1.2 s per DepthCache step) and buy nothing.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@functools.cache
def make(name: str) -> compressors.Compressor:
    return compressors.get(name, views=VIEWS)


@functools.cache
def jitted(name: str):
    """``(jit(step), traces)``: one compiled step per compressor, shared by the tests below."""
    compressor = make(name)
    traces = [0]

    def counted(state, frame):
        traces[0] += 1
        return compressor.step(state, frame)

    return jax.jit(counted, compiler_options=FAST_COMPILE), traces


@functools.cache
def episode(bad_depth: str | None = None, length: int = EPISODE, seed: int = 0):
    return tuple(fakes.fake_episode(VIEWS, length, seed=seed, bad_depth=bad_depth))


def run_loop(name: str, frames, state=None):
    step, _ = jitted(name)
    state = make(name).init() if state is None else state
    outputs = []
    for frame in frames:
        reduced, state = step(state, frame)
        outputs.append(reduced)
    return outputs, state


def assert_trees_close(actual, expected, what: str):
    leaves_a, tree_a = jax.tree_util.tree_flatten_with_path(actual)
    leaves_e, tree_e = jax.tree_util.tree_flatten_with_path(expected)
    assert tree_a == tree_e, f"{what}: tree structures differ"
    for (path, a), (_, e) in zip(leaves_a, leaves_e):
        a, e = np.asarray(a), np.asarray(e)
        key = what + jax.tree_util.keystr(path)
        assert a.shape == e.shape and a.dtype == e.dtype, (key, a.shape, e.shape, a.dtype, e.dtype)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, e, rtol=1e-5, atol=1e-5, err_msg=key)
        else:
            np.testing.assert_array_equal(a, e, err_msg=key)


def check_reduced(compressor: compressors.Compressor, frame, reduced, atol: float = 1e-5) -> None:
    """The `Reduced` invariants of ``compressor.kind`` (see the module docstring)."""
    tokens = np.asarray(reduced.tokens)
    mask = np.asarray(reduced.mask)
    sizes = np.asarray(reduced.sizes)
    assignment = np.asarray(reduced.assignment)
    # Non-finite tokens are replaced before anything else (`sanitize`): compare with the reference.
    clean = [fakes.sanitized(t) for t in frame.tokens]
    inputs = np.concatenate([tokens for tokens, _ in clean])
    bad = np.concatenate([rows for _, rows in clean])
    dim = VIEWS[0].token_dim
    assert tokens.shape == (NUM, dim) and tokens.dtype == np.float32
    assert mask.shape == (NUM,) and mask.dtype == np.bool_
    for field in (reduced.positions, reduced.sizes, reduced.assignment):
        assert field.shape == (NUM,) and field.dtype == np.int32
    assert reduced.num_tokens.shape == () and reduced.num_tokens.dtype == np.int32
    assert reduced.num_nonfinite.shape == () and reduced.num_nonfinite.dtype == np.int32
    assert int(reduced.num_nonfinite) == bad.sum()
    np.testing.assert_array_equal(reduced.positions, np.arange(NUM))
    assert int(reduced.num_tokens) == mask.sum() >= 1
    assert np.all(np.isfinite(tokens))
    assert np.all(tokens[~mask] == 0) and np.all(sizes[~mask] == 0) and np.all(sizes[mask] >= 1)
    np.testing.assert_array_equal(assignment[mask], np.flatnonzero(mask))
    offsets = np.cumsum([0] + [v.num_patches for v in VIEWS])
    # A non-finite token is never merged: it is its own token of size 1 (or dropped).
    kept_bad = bad & mask
    np.testing.assert_array_equal(sizes[kept_bad], 1)
    np.testing.assert_array_equal(assignment[bad & (assignment >= 0)], np.flatnonzero(kept_bad))
    if compressor.kind == compressors.DROP:
        assert set(np.unique(assignment[~mask])) <= {compressors.DROPPED}
        np.testing.assert_array_equal(sizes[mask], 1)
        np.testing.assert_allclose(
            tokens[mask], inputs[mask], rtol=0, atol=atol if bad.any() else 0
        )
        return
    for start, stop in zip(offsets[:-1], offsets[1:]):
        view_assignment = assignment[start:stop]
        assert np.all((view_assignment >= start) & (view_assignment < stop)), "left its view"
        assert sizes[start:stop][mask[start:stop]].sum() == stop - start
    assert np.all(mask[assignment]), "a patch is assigned to an invalid slot"
    np.testing.assert_array_equal(np.bincount(assignment, minlength=NUM), sizes)
    for slot in np.flatnonzero(mask):
        expected = inputs[assignment == slot].mean(axis=0)
        np.testing.assert_allclose(tokens[slot], expected, rtol=atol, atol=atol)


@pytest.mark.parametrize("name", NAMES)
def test_jit_step_satisfies_reduced_contract(name):
    compressor = make(name)
    frames = episode()
    outputs, _ = run_loop(name, frames)
    for frame, reduced in zip(frames, outputs):
        check_reduced(compressor, frame, reduced)


@pytest.mark.parametrize("name", NAMES)
def test_vmap_matches_loop(name):
    compressor = make(name)
    frames = episode(length=6, seed=1)
    # Three robots whose states already differ (each took a different first frame).
    _, s0 = run_loop(name, frames[0:1])
    _, s1 = run_loop(name, frames[1:2])
    _, s2 = run_loop(name, frames[2:3])
    states, batch = [s0, s1, s2], list(frames[3:6])
    expected = [jitted(name)[0](s, f) for s, f in zip(states, batch)]
    batched = jax.jit(jax.vmap(compressor.step), compiler_options=FAST_COMPILE)(
        fakes.stack(states), fakes.stack(batch)
    )
    assert_trees_close(batched, fakes.stack(expected), f"{name} vmap")


@pytest.mark.parametrize("name", NAMES)
def test_scan_matches_loop(name):
    compressor = make(name)
    frames = episode()

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def scanned(state, stacked):
        final, outputs = jax.lax.scan(lambda s, f: compressor.step(s, f)[::-1], state, stacked)
        return outputs, final

    outputs, final = scanned(compressor.init(), fakes.stack(frames))
    expected, expected_final = run_loop(name, frames)
    assert_trees_close(outputs, fakes.stack(expected), f"{name} scan outputs")
    assert_trees_close(final, expected_final, f"{name} scan final state")


@pytest.mark.parametrize("name", NAMES)
def test_compiles_once(name):
    frames = fakes.fake_episode(VIEWS, 12, seed=2)
    run_loop(name, frames)
    assert jitted(name)[1][0] == 1, "the step retraced (weak types or a state dtype drift?)"
    # Equal compressors are equal and hash alike, so they share jit caches as static arguments.
    assert compressors.get(name, views=VIEWS) == make(name)
    assert hash(compressors.get(name, views=VIEWS)) == hash(make(name))


@pytest.mark.parametrize("name", NAMES)
def test_step_preserves_state_structure_and_dtypes(name):
    compressor = make(name)
    expected = jax.eval_shape(compressor.init)
    state = compressor.init()
    check_state(expected, state)
    for frame in episode():
        _, state = jitted(name)[0](state, frame)
        check_state(expected, state)


@pytest.mark.parametrize("bad_depth", fakes.BAD_DEPTHS)
@pytest.mark.parametrize("name", NAMES)
def test_finite_outputs_on_bad_depth(name, bad_depth):
    compressor = make(name)
    frames = episode(bad_depth=bad_depth)
    outputs, state = run_loop(name, frames)
    for frame, reduced in zip(frames, outputs):
        check_reduced(compressor, frame, reduced)
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        leaf = np.asarray(leaf)
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf)), f"state{jax.tree_util.keystr(path)} not finite"


_compact = jax.jit(compact, static_argnums=1, compiler_options=FAST_COMPILE)


@pytest.mark.parametrize("name", NAMES)
def test_compact_never_drops_a_valid_token(name):
    outputs, _ = run_loop(name, episode())
    for reduced in outputs:
        mask = np.asarray(reduced.mask)
        count = int(mask.sum())
        valid_tokens = np.asarray(reduced.tokens)[mask]
        valid_positions = np.asarray(reduced.positions)[mask]
        valid_sizes = np.asarray(reduced.sizes)[mask].astype(np.float64)

        tokens, out_mask, positions = map(np.asarray, _compact(reduced, NUM))
        assert out_mask.sum() == count and np.all(out_mask[:count])
        np.testing.assert_array_equal(positions[:count], valid_positions)
        np.testing.assert_array_equal(tokens[:count], valid_tokens)

        # Too small: the overflow folds into the last slot; Σ size·token is preserved.
        capacity = 8
        assert count > capacity
        tokens, out_mask, positions = map(np.asarray, _compact(reduced, capacity))
        assert np.all(out_mask)
        slot_sizes = np.concatenate(
            [valid_sizes[: capacity - 1], [valid_sizes[capacity - 1 :].sum()]]
        )
        np.testing.assert_allclose(
            (slot_sizes[:, None] * tokens).sum(0),
            (valid_sizes[:, None] * valid_tokens).sum(0),
            rtol=1e-4,
            atol=1e-4,
        )
        np.testing.assert_array_equal(positions[: capacity - 1], valid_positions[: capacity - 1])


@pytest.mark.parametrize("name", NAMES)
def test_bfloat16_tokens_and_a_wrist_view_without_depth(name):
    """The other input variant in one compile: bfloat16 tokens (pi0.5 computes in bf16) keep their
    dtype in `Reduced`, and the wrist view may come without depth (``Frame.depth[1] = None``)."""
    views = (VIEWS[0], dataclasses.replace(VIEWS[1], depth_shape=None))
    compressor = compressors.get(name, views=views)
    frames = fakes.fake_episode(views, 6, seed=3)
    assert frames[0].depth[1] is None
    step = jax.jit(compressor.step, compiler_options=FAST_COMPILE)
    expected_state = jax.eval_shape(compressor.init)
    state = compressor.init()
    for frame in frames:
        frame = frame.replace(tokens=tuple(t.astype(jax.numpy.bfloat16) for t in frame.tokens))
        reduced, state = step(state, frame)
        assert reduced.tokens.dtype == jax.numpy.bfloat16
        check_state(expected_state, state)
        as_float32 = reduced.replace(tokens=reduced.tokens.astype(np.float32))
        check_reduced(compressor, frame, as_float32, atol=2e-2)


def _foreign_states(name: str):
    """``(what, state)`` pairs that the step must reject: batched, a leaf of another dtype, a state
    of another compressor type."""
    state = make(name).init()
    yield "batched", jax.tree.map(lambda x: jax.numpy.stack([x, x]), state)
    leaves, tree = jax.tree.flatten(state)
    other = np.float16 if np.issubdtype(leaves[0].dtype, np.integer) else np.int16
    yield "dtype", jax.tree.unflatten(tree, [leaves[0].astype(other), *leaves[1:]])
    foreign = "depthcache" if type(state) is type(make("identity").init()) else "identity"
    yield "structure", make(foreign).init()


@pytest.mark.parametrize("name", NAMES)
def test_step_rejects_a_foreign_state_at_trace_time(name):
    compressor = make(name)
    frame = episode()[0]
    for what, state in _foreign_states(name):
        with pytest.raises(ValueError, match=r"^state") as error:
            jax.eval_shape(compressor.step, state, frame)
        message = str(error.value)
        assert "expected" in message and "got" in message, (what, message)


@pytest.mark.parametrize("name", NAMES)
def test_nonfinite_tokens_are_replaced_never_merged_and_counted(name):
    """A NaN entry, inf/-inf tokens, a whole wrist view of NaN: outputs and state stay finite,
    `Reduced.num_nonfinite` counts them, each is its own token holding the view mean of the finite
    tokens (`check_reduced`), and the state evolves as on the clean episode wherever tokens do
    not enter it (DepthCache: the wrist machine, the depth-driven cycle)."""
    compressor = make(name)
    clean_frames = episode()
    frames = fakes.with_nonfinite_tokens(list(clean_frames))
    outputs, state = run_loop(name, frames)
    counts = []
    for frame, reduced in zip(frames, outputs):
        check_reduced(compressor, frame, reduced)
        counts.append(int(reduced.num_nonfinite))
    expected = [sum(int(fakes.sanitized(t)[1].sum()) for t in f.tokens) for f in frames]
    assert counts == expected and sum(counts) > 16
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        leaf = np.asarray(leaf)
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf)), f"state{jax.tree_util.keystr(path)} not finite"
    if hasattr(state, "nonfinite_count"):
        assert int(state.nonfinite_count) == sum(counts)
        _, clean_state = run_loop(name, clean_frames)
        for field in ("aux_mode", "aux_gripper", "phase", "reinit_count", "restore_count"):
            np.testing.assert_array_equal(getattr(state, field), getattr(clean_state, field), field)
